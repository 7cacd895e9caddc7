"""Installed into .venv-lerobot's site-packages as ``_moira_torchvision_cpu`` (with a ``.pth`` that imports it).

PyPI's Linux torchvision wheels are CUDA builds: beside a CPU-only torch their compiled ops fail to
load, and ``import torchvision`` then dies registering fake kernels for ``nms`` / ``qnms``, ops that
do not exist. LeRobot imports torchvision, and so does transformers (hence MiniLM) once it is
installed. This hook waits for the first ``import torchvision`` (it costs nothing before: torch is not
imported at startup), tries the compiled ops, and only if they do not load declares those two op
schemas so that torchvision's Python parts import; its compiled ops still raise if called.
``moira.policies.lerobot.import_lerobot`` does the same where this hook is not installed.
"""

import importlib.abc
import importlib.util
import sys
from pathlib import Path


def declare_missing_ops() -> None:
    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.origin is None:
        return
    import torch

    for lib in sorted(Path(spec.origin).parent.glob("_C*.so")):
        try:
            torch.ops.load_library(str(lib))
            return
        except (OSError, RuntimeError):
            break
    for op in ("nms", "qnms"):
        try:
            torch.library.define(f"torchvision::{op}", "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        except RuntimeError:
            pass


class _FirstImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torchvision":
            sys.meta_path.remove(self)
            try:
                declare_missing_ops()
            except Exception:  # noqa: BLE001 - never break an import from a startup hook
                pass
        return None  # the normal finders import it


if not any(isinstance(f, _FirstImport) for f in sys.meta_path):
    sys.meta_path.insert(0, _FirstImport())
