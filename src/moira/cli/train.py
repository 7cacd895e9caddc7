"""`moira train ...`: rebuild trained artefacts from seeds.

Examples::

    moira data record metaworld --out data/metaworld --episodes 12 --seed 0
    moira train metaworld --dataset data/metaworld --out src/moira/experts/pools/metaworld --seed 0
    moira train metaworld --dataset data/metaworld --out /tmp/pool --adapter-steps 500   # a quick try
    # an extra training seed for `moira bench metaworld --profile standard`: own recording seed,
    # rotated held-out fold, compute- and parameter-matched joint baselines
    moira train metaworld --dataset runs/data/metaworld-s1 --record-episodes 12 --seed 1 \
        --out runs/pools/metaworld-s1 --held-out fold:1 --baselines compute,params

Mount with ``app.add_typer(moira.cli.train.app, name="train")``.
"""

from __future__ import annotations

from pathlib import Path

import typer

from moira.cli.common import handle_errors

app = typer.Typer(help="Train backbones and LoRA experts.", no_args_is_help=True)


@app.callback()
def _train() -> None:
    """Train backbones and LoRA experts (one subcommand per benchmark)."""


@app.command("metaworld")
@handle_errors
def train_metaworld_cmd(
    dataset: Path = typer.Option(..., help="LeRobot dataset from `moira data record metaworld`."),
    out: Path = typer.Option(..., help="Pool folder to write (pool.yaml, backbone, adapters/)."),
    seed: int = typer.Option(0, help="Seed of every random choice."),
    backbone_steps: int = typer.Option(800, help="Backbone pretraining steps (thin on purpose)."),
    backbone_demos: int = typer.Option(1, help="Demonstrations per task for the backbone."),
    adapter_steps: int = typer.Option(2000, help="Steps per adapter (each specialist and the joint one)."),
    lora_rank: int = typer.Option(16, help="LoRA rank."),
    horizon: int = typer.Option(4, help="Action-chunk length H."),
    record_episodes: int = typer.Option(0, help="If > 0 and DATASET does not exist, record this many demos per task first."),
    held_out: str = typer.Option("", help="Comma-separated held-out tasks, or fold:N (HELD_OUT_FOLDS); default: the catalogue's."),
    baselines: str = typer.Option("", help="Extra joint adapters, comma-separated: compute (n_families x steps), params (n_families x rank)."),
    text_noise: float = typer.Option(None, help="Std of the noise on the instruction embedding in training (default: TrainConfig's, chosen by scripts/select_metaworld_noise.sh)."),
) -> None:
    """Train the Meta-World backbone, one LoRA adapter per family and the joint generalist."""
    from rich.console import Console

    from moira.policies.metaworld_mlp import MetaWorldMLPConfig
    from moira.train.metaworld import HELD_OUT_FOLDS, TrainConfig, train_pool

    console = Console(stderr=True)
    if record_episodes > 0 and not (dataset / "meta" / "info.json").is_file():
        from moira.data.metaworld_record import RecordConfig, print_record_stats, record_metaworld

        _, stats = record_metaworld(RecordConfig(out=dataset, episodes_per_task=record_episodes, seed=seed))
        print_record_stats(stats, console)
    if held_out.startswith("fold:"):
        held: tuple[str, ...] | None = HELD_OUT_FOLDS[int(held_out.removeprefix("fold:"))]
    else:
        held = tuple(t for t in held_out.split(",") if t) or None
    cfg = TrainConfig(dataset=dataset, out=out, seed=seed, backbone_steps=backbone_steps,
                      backbone_demos_per_task=backbone_demos, adapter_steps=adapter_steps, lora_rank=lora_rank,
                      lora_alpha=2 * lora_rank, model=MetaWorldMLPConfig(horizon=horizon), held_out=held,
                      baselines=tuple(b for b in baselines.split(",") if b),
                      **({"text_noise": text_noise} if text_noise is not None else {}))
    path = train_pool(cfg, console=console)
    typer.echo(f"wrote pool {path / 'pool.yaml'}")
