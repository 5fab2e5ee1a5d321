"""momo_rl.runs: the run directory, the metrics log kept across resumes, seeding, describing the machine."""

from __future__ import annotations

import csv
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from momo_rl.io import ExistsError, OutputError, read_marker
from momo_rl.runs import (
    MetricsLog,
    describe_machine,
    holds_run,
    refuse_unless_overwrite,
    seed_everything,
    start_fresh,
)


def test_metrics_log_drops_rows_after_the_resumed_step(tmp_path: Path) -> None:
    path = tmp_path / "metrics.csv"
    log = MetricsLog(path, ["step", "loss"], "step")
    for step in (10, 20, 30):
        log({"step": step, "loss": step / 10})
    log.close()
    resumed = MetricsLog(path, ["step", "loss"], "step", upto=20)
    resumed({"step": 30, "loss": 9.0})
    resumed.close()
    rows = list(csv.DictReader(path.open()))
    assert [(r["step"], r["loss"]) for r in rows] == [("10", "1.0"), ("20", "2.0"), ("30", "9.0")]
    # a fresh start (upto None) keeps nothing
    MetricsLog(path, ["step", "loss"], "step").close()
    assert list(csv.DictReader(path.open())) == []


def test_metrics_log_mirrors_non_empty_cells_to_wandb(tmp_path: Path) -> None:
    logged = []

    class FakeRun:
        def log(self, row: dict, step: int) -> None:
            logged.append((row, step))

        def finish(self) -> None:
            logged.append("finished")

    log = MetricsLog(tmp_path / "m.csv", ["frames", "a", "b"], "frames", wandb_run=FakeRun())
    log({"frames": 5, "a": 1.5, "b": ""})
    log.close()
    assert logged == [({"frames": 5, "a": 1.5}, 5), "finished"]


def test_run_directory_refused_replaced_or_started(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert not holds_run(run)
    start_fresh(run, "prog")
    assert read_marker(run)["program"] == "prog"
    (run / "metrics.csv").write_text("x")
    assert holds_run(run)
    with pytest.raises(ExistsError, match="resume=true"):
        refuse_unless_overwrite(run, "prog", overwrite=False, owns=("metrics.csv",))
    with pytest.raises(OutputError):  # another program's output is never replaced
        refuse_unless_overwrite(run, "other", overwrite=True, owns=("metrics.csv",))
    refuse_unless_overwrite(run, "prog", overwrite=True, owns=("metrics.csv",))
    start_fresh(run, "prog")
    assert not (run / "metrics.csv").exists() and read_marker(run)["program"] == "prog"


def test_seed_everything_repeats_every_generator() -> None:
    def draw() -> tuple[float, float, float]:
        return random.random(), float(np.random.rand()), float(torch.rand(()))  # noqa: NPY002

    seed_everything(3)
    first = draw()
    seed_everything(3)
    assert draw() == first


def test_describe_machine_names_the_cpu_and_versions() -> None:
    info = describe_machine("cpu")
    assert info["cpu_count"] and info["cpu"] and info["torch"] == torch.__version__
    assert info["cuda"] is None
