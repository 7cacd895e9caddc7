"""The LIBERO catalogue: the 130 ``.bddl`` task files of the ``libero`` package.

Two instruction strings exist per task: ``Task.language`` (derived from the file name; what openpi
and LeRobot evaluations send, the default) and the file's ``(:language ...)`` line. Hand-written
rephrasings of the spatial, object, goal and 10 suites live in ``data/libero_perturbed.yaml``.
"""

from __future__ import annotations

import re
from pathlib import Path

from moira.errors import TaskSetError
from moira.tasks.catalog import DATA, TaskInfo, read_data_yaml, register_catalog

__all__ = ["LIBERO_PERTURBED_SUITES", "LIBERO_SUITES", "libero_catalog", "libero_language_from_stem"]

#: The LIBERO suites, in the benchmark's own order. Other folders under ``bddl_files`` are ignored.
LIBERO_SUITES: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
#: Suites whose every task must ship hand-written rephrasings (libero_90 needs none).
LIBERO_PERTURBED_SUITES: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10")

# LIBERO-100 file names carry a scene prefix ("KITCHEN_SCENE3_", "LIVING_ROOM_SCENE10_"); the
# benchmark's Task.language drops it. File names of the three small suites start lower-case and
# have none, which is how the benchmark tells them apart.
_SCENE_PREFIX = re.compile(r"^.*?SCENE\d+_")
_LANGUAGE_LINE = re.compile(r"\(:language\s+(.*?)\)\s*$", re.MULTILINE)


def libero_language_from_stem(stem: str) -> str:
    """``Task.language`` as LIBERO derives it from a ``.bddl`` file stem.

    The rule of ``libero.libero.benchmark``: a stem starting with an upper-case letter (LIBERO-100)
    loses everything up to and including ``SCENE<n>_``; then underscores become spaces.

    >>> libero_language_from_stem("KITCHEN_SCENE3_turn_on_the_stove")
    'turn on the stove'
    """
    if stem[:1].isupper():
        stem = _SCENE_PREFIX.sub("", stem, count=1)
    return " ".join(stem.split("_"))


def _same_text(a: str, b: str) -> bool:
    """Whether two instruction strings differ only in case, spacing or a final full stop."""

    def norm(s: str) -> str:
        return " ".join(s.lower().strip().rstrip(".").split())

    return norm(a) == norm(b)


def _libero_perturbed() -> dict[str, tuple[str, ...]]:
    data = read_data_yaml(DATA / "libero_perturbed.yaml", "the LIBERO rephrasings file") or {}
    if not isinstance(data, dict):
        raise TaskSetError("libero_perturbed.yaml must map task ids to lists of rephrasings")
    out = {}
    for task, texts in data.items():
        if not isinstance(texts, list) or not all(isinstance(t, str) and t.strip() for t in texts):
            raise TaskSetError(f"libero_perturbed.yaml: task {task!r} must list non-empty strings, got {texts!r}")
        out[str(task)] = tuple(t.strip() for t in texts)
    return out


def libero_catalog(root: str | Path | None = None, perturbed: dict[str, tuple[str, ...]] | None = None) -> list[TaskInfo]:
    """Parse LIBERO's ``.bddl`` task files into a catalogue.

    Args:
        root: the ``bddl_files`` folder (one sub-folder per suite); default the ``libero``
            package's, from :func:`moira.assets.libero_bddl_root`.
        perturbed: task id → rephrasings; default the bundled ``libero_perturbed.yaml``.

    Returns:
        The tasks of the five suites (suite order, file names sorted within a suite).

    Raises:
        TaskSetError: a ``.bddl`` file has no ``(:language ...)`` line, or a rephrasing names a
            task that does not exist.
        MissingDependencyError: ``root`` is not given and the ``libero`` package is not installed.
    """
    if root is None:
        from moira.assets import libero_bddl_root

        root = libero_bddl_root()
    root = Path(root)
    if not root.is_dir():
        raise TaskSetError(f"{root}: no such LIBERO bddl folder")
    rephrased = _libero_perturbed() if perturbed is None else perturbed
    tasks: list[TaskInfo] = []
    for suite in LIBERO_SUITES:
        folder = root / suite
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.bddl")):
            text = path.read_text(encoding="utf-8", errors="replace")
            m = _LANGUAGE_LINE.search(text)
            if m is None:
                raise TaskSetError(f"{path}: no (:language ...) line in this LIBERO task file")
            bddl = " ".join(m.group(1).split())
            language = libero_language_from_stem(path.stem)
            tasks.append(
                TaskInfo(
                    id=path.stem,
                    suite=suite,
                    instruction=language,
                    alt_instructions=() if _same_text(bddl, language) else (bddl,),
                    perturbed=rephrased.get(path.stem, ()),
                    instruction_source="libero Task.language (derived from the .bddl file name)",
                )
            )
    known = {t.id for t in tasks}
    stray = sorted(set(rephrased) - known)
    if tasks and stray:
        raise TaskSetError(f"libero_perturbed.yaml names tasks that are not LIBERO tasks: {stray}")
    return tasks



register_catalog("libero", libero_catalog)
