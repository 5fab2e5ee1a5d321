"""What every training run does around its loop: the run directory, seeding, the metrics log, and a
description of the machine it ran on (for provenance in run, dataset, evaluation and benchmark outputs).

Both trainers (``train_repr.py``, ``train_tracker.py``) use it. Nothing here imports torch at module load:
a refused rerun of a trainer stays cheap.
"""

from __future__ import annotations

import csv
import importlib.util
import os
import platform
import random
import shutil
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

from momo_rl.io import ExistsError, check_overwrite, mark_output

# ---- the run directory ------------------------------------------------------------------------------------


def holds_run(run_dir: Path) -> bool:
    """True when ``run_dir`` exists and is not empty."""
    return run_dir.is_dir() and any(run_dir.iterdir())


def refuse_unless_overwrite(run_dir: Path, program: str, overwrite: bool, owns: Sequence[str],
                            legacy: Sequence[str] = ()) -> None:
    """A directory holding a run is refused unless ``overwrite`` and it is ``program``'s own output."""
    if not overwrite:
        raise ExistsError(f"{run_dir} already holds a run (pass resume=true to continue it or "
                          f"overwrite=true to replace it)")
    check_overwrite(run_dir, True, program, owns=owns, legacy=legacy)


def start_fresh(run_dir: Path, program: str) -> None:
    """Empty ``run_dir`` (call :func:`refuse_unless_overwrite` first), create it and mark it as
    ``program``'s output."""
    if holds_run(run_dir):
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    mark_output(run_dir, program)


def load_script(relative: str) -> ModuleType:
    """Import a script of this repository that is no package module (``train_repr.py``,
    ``train_tracker.py``, ``datasets/generate.py``: ``relative`` to the repository root) by its path, once
    per process, without editing ``sys.path``."""
    from momo_rl.config import REPO_ROOT

    path = REPO_ROOT / relative
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: it is one of this repository's entry points")
    name = "_momo_script_" + relative.replace("/", "_").removesuffix(".py")
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


# ---- seeding and torch settings --------------------------------------------------------------------------


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's legacy global and torch's generators (checkpoints capture all three)."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (seed the legacy global state other code may draw from)
    torch.manual_seed(seed)


def configure_torch(threads: int, flush_denormal: bool) -> None:
    """``threads`` > 0: torch's CPU thread count. Flushing subnormal floats to zero avoids the CPU's slow
    path, which MoMo's activations and Adam moments reach after a few thousand steps."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(flush_denormal)


# ---- logging ----------------------------------------------------------------------------------------------


def start_wandb(run_dir: Path, config: Mapping[str, Any], *, project: str, mode: str, name: str,
                **init_kwargs: Any) -> Any:
    """A wandb run writing under ``run_dir``; ``mode="online"`` needs WANDB_API_KEY (never prompts)."""
    try:
        import wandb
    except ImportError:
        raise RuntimeError("wandb=true but wandb is not installed: pip install wandb, or wandb=false"
                           ) from None
    if mode == "online" and not os.environ.get("WANDB_API_KEY"):
        raise RuntimeError("wandb_mode=online needs WANDB_API_KEY in the environment (no login prompt)")
    return wandb.init(project=project, mode=mode, dir=str(run_dir), config=dict(config), name=name,
                      **init_kwargs)


class MetricsLog:
    """``metrics.csv`` with one row per log event, kept across resumes: on resume (``upto`` not None) the
    rows a killed run logged after the checkpoint it resumes from (``row[step_key] > upto``) are dropped.
    Rows are mirrored to ``wandb_run`` (empty cells left out) when one is given."""

    def __init__(self, path: Path, fields: Sequence[str], step_key: str, upto: int | None = None,
                 wandb_run: Any = None, extrasaction: str = "raise") -> None:
        rows = []
        if path.exists() and upto is not None:
            with path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r[step_key]) <= upto]
        self.step_key, self.wandb = step_key, wandb_run
        self.file = path.open("w", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=list(fields), extrasaction=extrasaction)
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.file.flush()

    def __call__(self, row: Mapping[str, Any]) -> None:
        self.writer.writerow(row)
        self.file.flush()
        if self.wandb is not None:
            self.wandb.log({k: v for k, v in row.items() if v != ""}, step=int(row[self.step_key]))

    def close(self, finish_wandb: bool = True) -> None:
        self.file.close()
        if finish_wandb and self.wandb is not None:
            self.wandb.finish()


# ---- the machine ------------------------------------------------------------------------------------------


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe_machine(device: str | None = None) -> dict[str, Any]:
    """This machine, for provenance: host, OS, CPU model and count, Python, torch (version, CPU threads)
    and the GPU's name when ``device`` is a CUDA device (or, with no device given, when CUDA is there)."""
    import torch

    cuda = device.startswith("cuda") if device is not None else torch.cuda.is_available()
    return {"host": platform.node(), "platform": platform.platform(), "cpu": cpu_name(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(device if device is not None else 0) if cuda else None}
