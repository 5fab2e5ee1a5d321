"""Checkpoints that can be trusted: atomic, checksummed, self-describing, with RNG states for exact resume.

A checkpoint file is ``MAGIC | sha256(payload) | payload`` where the payload is a ``torch.save`` of a plain
dict (loaded back with ``weights_only=True``)::

    format, kind, step, config (the full resolved config as a dict), state {name: state_dict},
    rng (python / numpy / torch / cuda states and any extra torch.Generator), dataset_hash, scaler, extra

Generic on purpose: ``train_repr.py`` stores a representation, the SAC tracker its actor/critics; both use
:func:`save_checkpoint`, :func:`load_checkpoint`, :func:`latest_checkpoint`, :func:`check_compatible` and
the RNG helpers. :func:`load_representation` rebuilds a trained representation from the stored model
config alone, without any training code.
"""

from __future__ import annotations

import hashlib
import io
import json
import random
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from momo_rl.io import ExistsError, atomic_write_bytes

MAGIC = b"MOMO-RL-CKPT-v1\n"
FORMAT = 1
_DIGEST = 32
_NAME = re.compile(r"^step_(\d+)\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt, or does not fit the run that loads it."""


@dataclass
class Checkpoint:
    kind: str
    step: int
    config: dict[str, Any]
    state: dict[str, Any]
    rng: dict[str, Any] | None = None
    dataset_hash: str | None = None
    scaler: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


# -- RNG state --------------------------------------------------------------------------------------------

def capture_rng_state(generators: Mapping[str, torch.Generator] | None = None) -> dict[str, Any]:
    """Python, NumPy, torch CPU (and CUDA when initialised) RNG states, plus named extra generators."""
    np_state = np.random.get_state()  # noqa: NPY002 (the legacy global state is what code seeds)
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "torch": torch.get_rng_state(),
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any],
                      generators: Mapping[str, torch.Generator] | None = None) -> None:
    """Inverse of :func:`capture_rng_state`; a named generator missing from ``state`` is an error.

    RNG states are CPU byte tensors whatever ``map_location`` the checkpoint was loaded with."""
    random.setstate(_as_tuple(state["python"]))
    n = state["numpy"]
    keys = n["keys"].cpu().numpy().astype(np.uint32)
    np.random.set_state((n["name"], keys, n["pos"], n["has_gauss"], n["cached"]))  # noqa: NPY002
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
    for name, gen in (generators or {}).items():
        if name not in state.get("generators", {}):
            raise CheckpointError(f"checkpoint has no state for the random generator {name!r}")
        gen.set_state(state["generators"][name].cpu())


def _as_tuple(x: Any) -> Any:
    return tuple(_as_tuple(v) for v in x) if isinstance(x, list | tuple) else x


# -- save / load ------------------------------------------------------------------------------------------

def _state_of(obj: Any) -> Any:
    return obj.state_dict() if hasattr(obj, "state_dict") else obj


def save_checkpoint(path: str | Path, *, kind: str, step: int, config: Mapping[str, Any],
                    state: Mapping[str, Any], rng: Mapping[str, Any] | None = None,
                    dataset_hash: str | None = None, scaler: Mapping[str, Any] | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write a checkpoint atomically. ``state`` maps names to modules/optimizers (their ``state_dict()`` is
    stored) or to plain state dicts; ``rng`` is usually :func:`capture_rng_state` ()."""
    payload = {
        "format": FORMAT, "kind": kind, "step": int(step), "config": dict(config),
        "state": {k: _state_of(v) for k, v in state.items()}, "rng": None if rng is None else dict(rng),
        "dataset_hash": dataset_hash, "scaler": None if scaler is None else dict(scaler),
        "extra": dict(extra or {}),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    return atomic_write_bytes(path, MAGIC + hashlib.sha256(body).digest() + body)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read and verify a checkpoint file (or the latest one in a run directory)."""
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(f"no checkpoint (step_*.pt) in {path} or {path / 'checkpoints'}")
        path = found
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise CheckpointError(f"{path} is not a momo-rl checkpoint (bad header)")
    digest, body = data[len(MAGIC): len(MAGIC) + _DIGEST], data[len(MAGIC) + _DIGEST:]
    if len(digest) != _DIGEST or hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} is corrupt or truncated (checksum mismatch, {len(data)} bytes)")
    try:
        p = torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
    except Exception as e:  # a checksummed payload that still fails to unpickle
        raise CheckpointError(f"{path} could not be read: {e}") from e
    if p.get("format") != FORMAT:
        raise CheckpointError(f"{path} has checkpoint format {p.get('format')!r}, this code reads {FORMAT}")
    return Checkpoint(kind=p["kind"], step=p["step"], config=p["config"], state=p["state"], rng=p["rng"],
                      dataset_hash=p["dataset_hash"], scaler=p["scaler"], extra=p["extra"], path=path)


def export_checkpoint(src: str | Path, dst: str | Path, keep: Iterable[str] = ("model", "dual"),
                      overwrite: bool = False) -> Path:
    """Write a weights-only copy of ``src`` (file or run directory) to ``dst``, for shipping.

    Keeps the ``keep`` states, the config, the Δ scaler, the dataset hash and ``extra``; drops the optimizer
    and RNG states (a third of the size of a representation checkpoint), so the copy loads for inference
    (:func:`load_representation`) but cannot be resumed. ``extra["exported_from"]`` records the source.
    """
    ckpt = load_checkpoint(src)
    dst = Path(dst)
    if dst.exists() and not overwrite:
        raise ExistsError(f"{dst} exists: pass overwrite=True to replace it")
    missing = [k for k in keep if k not in ckpt.state]
    if missing:
        raise CheckpointError(f"{ckpt.path} has no {missing} state to export")
    dropped = sorted(set(ckpt.state) - set(keep))
    extra = {**ckpt.extra, "exported_from": {"path": str(ckpt.path), "step": ckpt.step, "dropped": dropped}}
    return save_checkpoint(dst, kind=ckpt.kind, step=ckpt.step, config=ckpt.config,
                           state={k: ckpt.state[k] for k in keep}, rng=None, dataset_hash=ckpt.dataset_hash,
                           scaler=ckpt.scaler, extra=extra)


def checkpoint_path(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:09d}.pt"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of every ``step_*.pt`` under ``run_dir/checkpoints`` (or ``run_dir`` itself), by step."""
    run_dir = Path(run_dir)
    found = []
    for d in (run_dir / "checkpoints", run_dir):
        if d.is_dir():
            found += [(int(m.group(1)), f) for f in d.iterdir() if (m := _NAME.match(f.name))]
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def prune_checkpoints(run_dir: str | Path, keep: int) -> None:
    """Delete all but the ``keep`` most recent checkpoints (keep ≤ 0 keeps everything)."""
    if keep > 0:
        for _, f in list_checkpoints(run_dir)[:-keep]:
            f.unlink(missing_ok=True)


def flatten_config(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dict as ``{"a.b.c": value}`` (to compare two configs key by key)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten_config(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_compatible(ckpt: Checkpoint, *, config: Mapping[str, Any] | None = None,
                     dataset_hash: str | None = None, kind: str | None = None,
                     may_differ: Iterable[str] = ()) -> None:
    """Raise :class:`CheckpointError` naming every mismatch: kind, dataset hash, or config keys other than
    ``may_differ`` (dotted keys; a key ending in ``.*`` or a prefix ``a.`` covers its whole section)."""
    where = ckpt.path or "checkpoint"
    if kind is not None and ckpt.kind != kind:
        raise CheckpointError(f"{where} holds a {ckpt.kind!r} checkpoint, expected {kind!r}")
    if dataset_hash is not None and ckpt.dataset_hash != dataset_hash:
        raise CheckpointError(f"{where} was trained on dataset {ckpt.dataset_hash!r}, "
                              f"but the dataset given has content hash {dataset_hash!r}")
    if config is not None:
        allowed = [k.removesuffix("*") for k in may_differ]
        old, new = flatten_config(ckpt.config), flatten_config(config)
        diff = [k for k in sorted(set(old) | set(new)) if old.get(k, "<missing>") != new.get(k, "<missing>")
                and not any(k == a or (a.endswith(".") and k.startswith(a)) for a in allowed)]
        if diff:
            shown = ", ".join(f"{k}: {old.get(k, '<missing>')!r} -> {new.get(k, '<missing>')!r}"
                              for k in diff)
            raise CheckpointError(f"{where} has an incompatible config ({shown})")


# -- which environment a checkpoint belongs to ------------------------------------------------------------

DATASET_ENV = "dataset_env"  # extra key: the training dataset's environment identity
_ENV_KEYS = ("map", "map_name", "env", "env_id", "env_name")


def map_name(name: str) -> str:
    """A map as its name: ``configs/maps/contour.yaml`` and ``contour`` are the same map."""
    return Path(name).stem if name.endswith((".yaml", ".yml")) else name


def dataset_env(meta: Mapping[str, Any], obs_dim: int | None = None) -> dict[str, Any]:
    """The environment identity of a dataset, from its meta.json: env id, map name, observation size.

    Stored in a representation checkpoint's ``extra[DATASET_ENV]``, it lets the checkpoint be used on any
    dataset of the same environment (another collection seed, the shipped data), not only its own."""
    dim = meta.get("obs_dim", obs_dim)
    env, name = meta.get("env"), meta.get("map")
    return {"env": env if isinstance(env, str) else None,
            "map": map_name(name) if isinstance(name, str) else None,
            "obs_dim": None if dim is None else int(dim)}


def _find_env_names(tree: Any, prefix: str = "") -> dict[str, str]:
    """Every string value under a key named map/env/... in a nested config, by dotted key."""
    found: dict[str, str] = {}
    if isinstance(tree, Mapping):
        for k, v in tree.items():
            key = f"{prefix}{k}"
            if isinstance(v, Mapping):
                found.update(_find_env_names(v, f"{key}."))
            elif str(k) in _ENV_KEYS and isinstance(v, str) and v:
                found[key] = v
    return found


def _training_dataset_env(config: Mapping[str, Any]) -> dict[str, str]:
    """map/env from the meta.json of the dataset directory named by the checkpoint's ``dataset`` key."""
    path = config.get("dataset") if isinstance(config, Mapping) else None
    if not isinstance(path, str) or not path:
        return {}
    meta_file = Path(path) / "meta.json"
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, ValueError):
        return {}
    return {f"{meta_file}:{k}": v for k, v in meta.items() if k in ("map", "env") and isinstance(v, str)}


def check_dataset_env(ckpt: Checkpoint, dataset_meta: Mapping[str, Any], source: str | Path | None = None,
                      obs_dim: int | None = None) -> dict[str, Any]:
    """May ``ckpt`` (a representation) be used on the dataset described by ``dataset_meta``?

    A checkpoint that records its training data's environment (``extra[DATASET_ENV]``) fits ANY dataset
    of the same env id, map and observation size; another map or env raises :class:`CheckpointError`
    naming both, and data other than the training data (content hash) is only a warning, returned in
    ``"warnings"`` for the caller to show. An older checkpoint without the record passes on its own
    training data (same hash), else by the map/env names in its config or extra, or in the meta.json of
    the training dataset its config names when that still exists; with none of them it is refused.
    Returns ``{"dataset_hash_match", "recorded_env", "warnings"}``.
    """
    where = source or ckpt.path or "checkpoint"
    train_hash = (dataset_meta.get("content_hash") or {}).get("train")
    same_data = ckpt.dataset_hash is not None and ckpt.dataset_hash == train_hash
    recorded = ckpt.extra.get(DATASET_ENV) if isinstance(ckpt.extra, Mapping) else None
    if isinstance(recorded, Mapping):
        return _check_recorded_env(ckpt, recorded, dataset_env(dataset_meta, obs_dim), where, same_data,
                                   train_hash)
    return _check_legacy_env(ckpt, dataset_meta, where, same_data, train_hash)


def _check_recorded_env(ckpt: Checkpoint, recorded: Mapping[str, Any], theirs: Mapping[str, Any], where: Any,
                        same_data: bool, train_hash: Any) -> dict[str, Any]:
    """check_dataset_env for a checkpoint that records its training data's env, map and observation size."""
    mine = {k: recorded.get(k) for k in ("env", "map", "obs_dim")}
    info = {"dataset_hash_match": same_data, "recorded_env": mine, "warnings": []}

    def shown(e: Mapping[str, Any]) -> str:
        return f"map {e['map']!r} (env {e['env']!r}, observations of size {e['obs_dim']})"

    both = [k for k in mine if mine[k] is not None and theirs[k] is not None]
    differ = [k for k in both if mine[k] != theirs[k]]
    if differ:
        raise CheckpointError(f"checkpoint {where} was trained on {shown(mine)}, but the dataset is "
                              f"{shown(theirs)} (they differ in {', '.join(differ)})")
    if not same_data and not {"env", "map"} & set(both):
        raise CheckpointError(f"checkpoint {where} was trained on {shown(mine)}; the dataset records "
                              f"{shown(theirs)}: no map or env to compare")
    if not same_data:
        info["warnings"].append(
            f"{where} was trained on other data of map {mine['map']!r} (training dataset hash "
            f"{str(ckpt.dataset_hash)[:12]}…, this dataset's {str(train_hash)[:12]}…)")
    return info


def _check_legacy_env(ckpt: Checkpoint, dataset_meta: Mapping[str, Any], where: Any, same_data: bool,
                      train_hash: Any) -> dict[str, Any]:
    """check_dataset_env for an older checkpoint without the env record: compare the map/env names it has."""
    names = {**_find_env_names(ckpt.config), **_find_env_names(ckpt.extra, "extra.")}
    names.update(_training_dataset_env(ckpt.config))
    info = {"dataset_hash_match": same_data, "recorded_env": names, "warnings": []}
    if same_data:
        return info
    mismatches = []
    compared = False
    for name in ("map", "env"):
        theirs = dataset_meta.get(name)
        if not isinstance(theirs, str):
            continue
        for key, value in names.items():
            if re.split(r"[.:]", key)[-1].startswith(name):
                compared = True
                if map_name(value) != map_name(theirs):
                    mismatches.append(f"{key}={value!r} but the dataset's {name} is {theirs!r}")
    if mismatches:
        raise CheckpointError(f"checkpoint {where} does not match the dataset: " + "; ".join(mismatches))
    if not compared:
        raise CheckpointError(
            f"checkpoint {where} was trained on dataset {ckpt.dataset_hash!r}, not this one "
            f"({train_hash!r}), and records no map/env name to compare with the dataset's "
            f"{ {k: dataset_meta.get(k) for k in ('map', 'env')} }"
        )
    info["warnings"].append(f"{where} was trained on other data of the same map/env (training dataset hash "
                            f"{str(ckpt.dataset_hash)[:12]}…, this dataset's {str(train_hash)[:12]}…)")
    return info


# -- representations --------------------------------------------------------------------------------------

REPRESENTATION_KIND = "representation"


def load_representation(path: str | Path, device: str | torch.device = "cpu", dataset: Any = None):
    """A trained representation (``encode``, ``transition``) from a checkpoint file or run directory.

    Needs only the checkpoint: the model config stored in it rebuilds the architecture. The returned
    module is in eval mode; its ``delta_scaler`` attribute holds the dataset's Δ scaler state (or None),
    ``dataset_hash`` the content hash of the data it was trained on and ``dataset_env`` that data's
    environment identity (:func:`dataset_env`; None for older checkpoints).

    ``dataset`` (an ``OfflineDataset``, a dataset directory or its meta dict) checks that the checkpoint
    belongs to that dataset's environment (:func:`check_dataset_env`): another map or env raises
    :class:`CheckpointError`, other data of the same map only warns.
    """
    from momo_rl.config import from_dict
    from momo_rl.models.config import ModelConfig
    from momo_rl.models.representation import make_representation

    ckpt = load_checkpoint(path, map_location=device)
    if ckpt.kind != REPRESENTATION_KIND:
        raise CheckpointError(f"{ckpt.path} holds a {ckpt.kind!r} checkpoint, not a representation")
    if "model" not in ckpt.config or "model" not in ckpt.state:
        raise CheckpointError(f"{ckpt.path} has no model config or weights")
    if dataset is not None:
        for message in check_dataset_env(ckpt, _dataset_meta(dataset))["warnings"]:
            warnings.warn(message, stacklevel=2)
    model = make_representation(from_dict(ModelConfig, ckpt.config["model"]), device=device)
    try:
        model.load_state_dict(ckpt.state["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{ckpt.path}: weights do not fit the stored model config: {e}") from e
    model.eval()
    model.delta_scaler = ckpt.scaler
    model.dataset_hash = ckpt.dataset_hash
    model.dataset_env = ckpt.extra.get(DATASET_ENV)
    model.trained_steps = ckpt.step
    return model


def _dataset_meta(dataset: Any) -> Mapping[str, Any]:
    if isinstance(dataset, Mapping):
        return dataset
    if hasattr(dataset, "meta"):
        return dataset.meta
    meta_file = Path(dataset) / "meta.json"
    try:
        return json.loads(meta_file.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"cannot read the dataset metadata {meta_file}: {e}") from None
