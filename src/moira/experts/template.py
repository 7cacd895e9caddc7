"""The commented pool template ``moira pools init`` writes, and the JSON Schema beside it.

The template is a complete, valid pool of three experts (two specialists and a generalist fallback)
with every kind of field a user's pool needs: both meta-descriptions, examples with their tasks,
rephrasings, a fallback, a backbone with adapters, and (commented) an expert that is a policy of its
own. It has enough in-scope texts to be calibrated at alpha 0.05 as it stands (24: 6 examples, the
dev half of 18 rephrasings twice), so ``init``, ``calibrate`` and ``route`` run before anything is
edited; ``pools check`` then lists what is left (the adapter folders, until they exist).
"""

from __future__ import annotations

import json
from pathlib import Path

from moira.errors import InputError
from moira.experts.manifest import manifest_schema

__all__ = ["SCHEMA_FILE", "TEMPLATE", "write_template"]

#: The schema file ``write_template`` puts beside the manifest (its first line points editors at it).
SCHEMA_FILE = "pool.schema.json"

TEMPLATE = """\
# yaml-language-server: $schema=pool.schema.json
# A MoIRA expert pool. Every field is explained in docs/pools.md; pool.schema.json (`moira pools schema`)
# lets an editor complete and check this file. Relative paths are relative to this file's folder.
#
#   moira pools check {path}                  # everything to fix before serving, in one go
#   moira calibrate --pool {path}             # abstention thresholds, written into this file
#   moira route --pool {path} "wipe the counter"
name: {name}
description: Two kitchen specialists and a generalist fallback, LoRA adapters on one shared backbone.

# The shared base model the adapters below were trained on: a registered kind (metaworld-mlp, with
# `path` and `config`) or any name, for display, of a model served elsewhere.
backbone:
  kind: my-vla
  # path: backbone.safetensors
  # sha256: <sha256 of the weights file, checked before loading>

# The expert that takes the instructions the router abstains on (no expert fits: "make me a
# sandwich"). Without a fallback such an instruction is refused.
fallback: generalist

# The router this pool recommends: embedding (MiniLM similarity; fast, no torch), prompt (a small LM
# reads the descriptions) or cascade (MiniLM, then the LM where MiniLM is unsure). descriptions: which
# texts it compares with: simple | abstract | examples | all (both descriptions and the examples).
routing:
  router: embedding
  descriptions: all

# `moira calibrate` adds a `calibration:` block here: the score below which the router abstains.

experts:
- id: pick_place
  name: Pick-and-place specialist
  descriptions:
    # Literal actions and objects, in the words a user would use.
    simple: picks up cups, bowls and plates and puts them in the sink, on the dish rack or in the cupboard
    # The intent, without object names.
    abstract: carries kitchenware from where it lies to where it is washed, dried or stored
  # Instructions the expert was trained on, each with its task. Calibration routes every example with
  # its own task hidden, and leave-one-out evaluation hides a task's examples: give each a `task`.
  examples:
  - instruction: put the cup in the sink
    task: cup-to-sink
    # Meaning-preserving rephrasings (other words, same task). The router never reads them: half of
    # them (the dev half) calibrate abstention, `moira eval routing --perturbed` scores all of them.
    rephrasings:
    - place the cup into the sink
    - move the mug over to the sink
    - drop the cup in the sink
  - instruction: put the bowl on the dish rack
    task: bowl-to-rack
    rephrasings:
    - place the bowl on the drying rack
    - set the bowl onto the dish rack
    - move the bowl to the rack
  - instruction: put the plate in the cupboard
    task: plate-to-cupboard
    rephrasings:
    - store the plate in the cupboard
    - place the plate inside the cupboard
    - move the plate into the cabinet
  # The tasks this expert is responsible for (the ground truth of routing evaluation).
  tasks: [cup-to-sink, bowl-to-rack, plate-to-cupboard]
  # Its LoRA adapter on the backbone: a PEFT folder (adapter_config.json + adapter_model.safetensors).
  adapter:
    path: adapters/pick_place
    # sha256: <sha256 of adapter_model.safetensors, checked before loading>
- id: wipe
  name: Wiping specialist
  descriptions:
    simple: wipes the table, the counter or the stove top with a sponge or a cloth
    abstract: cleans flat surfaces by sweeping a soft tool across them
  examples:
  - instruction: wipe the table with the sponge
    task: wipe-table
    rephrasings:
    - clean the table using the sponge
    - use the sponge to wipe down the table
    - scrub the table with a sponge
  - instruction: wipe the counter with the cloth
    task: wipe-counter
    rephrasings:
    - clean the countertop with the cloth
    - use a cloth to wipe the counter
    - give the counter a wipe with the rag
  - instruction: clean the stove top
    task: clean-stove
    rephrasings:
    - wipe down the stove
    - scrub the hob clean
    - clean the cooktop surface
  tasks: [wipe-table, wipe-counter, clean-stove]
  adapter: adapters/wipe
  # An expert can instead be a whole policy of its own (then drop `adapter`):
  # policy: {{kind: remote, url: "ws://robot-2.local:8000"}}   # an openpi-protocol policy server
  # policy: {{kind: lerobot, path: lerobot/act-wipe}}          # a LeRobot policy folder
- id: generalist
  name: Kitchen generalist
  descriptions:
    simple: does any kitchen task reasonably well
    abstract: one policy tuned on every task at once, for instructions no specialist fits
  adapter: adapters/generalist
"""


def write_template(folder: str | Path, name: str | None = None, force: bool = False) -> Path:
    """Write ``pool.yaml`` (the template) and ``pool.schema.json`` into ``folder`` (created if needed).

    Args:
        folder: where the pool goes.
        name: the pool's name (default: the folder's name, made a valid id).
        force: overwrite an existing ``pool.yaml``.

    Returns:
        The manifest's path.

    Raises:
        InputError: ``pool.yaml`` exists already (and not ``force``), or the name is not a valid id.
    """
    import re

    folder = Path(folder)
    path = folder / "pool.yaml"
    if path.exists() and not force:
        raise InputError(f"{path} exists already: choose another folder, or pass --force to overwrite it")
    name = name or re.sub(r"[^A-Za-z0-9_.\-]+", "-", folder.resolve().name).strip("-.") or "my-pool"
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]*", name):
        raise InputError(f"pool name {name!r} is not an id: use letters, digits, '_', '.', '-' (and start with a letter or digit)")
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(TEMPLATE.format(name=name, path=path), encoding="utf-8")
    (folder / SCHEMA_FILE).write_text(json.dumps(manifest_schema(), indent=2) + "\n", encoding="utf-8")
    return path
