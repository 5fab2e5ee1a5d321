"""Preference-labelled offline datasets: labelling, trajectory split, memory-mapped storage, hash, load.

On disk (one directory, written atomically)::

    <path>/meta.json            format version, α, the fitted Δ scaler, counts, per-file hashes, user metadata
    <path>/train/steps/...      TensorDict [N_train] memmap: observation, action, ("next", "observation"),
                                ("next", "cost"), ("next", "done"), episode (0..E_train-1), delta, extras
    <path>/train/traj/...       TensorDict [E_train] memmap: start, length, cvar, delta, risk_level,
                                source_episode (the trajectory's id in the transitions given to write_dataset)
    <path>/held/...             the same for the held-out trajectories (the planner's decoding support D_held)

Every trajectory's raw statistic is its Rockafellar–Uryasev CVaR_α (``momo_rl.data.cvar``); the Δ scaler is
fitted on the training trajectories only and then labels both splits, so held-out Δ may clip to 0 or 1.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from momo_rl.data.cvar import segment_cvar
from momo_rl.data.scaler import DeltaScaler, preference_labels
from momo_rl.io import atomic_directory, atomic_write_json, mark_output

__all__ = ["DATASET_FILES", "DATASET_PROGRAM", "FORMAT_VERSION", "SPLITS", "DatasetError", "OfflineDataset",
           "write_dataset", "load_dataset"]

FORMAT_VERSION = 1
SPLITS = ("train", "held")
META_FILE = "meta.json"
# The ownership marker of a dataset directory (momo_rl.io.mark_output) and the names a dataset holds
# (overview.png: datasets/plot.py's default figure), so overwrite=true replaces nothing else.
DATASET_PROGRAM = "momo_rl.dataset"
DATASET_FILES = (META_FILE, "train/*", "held/*", "overview.png")
OBS, ACTION, NEXT_OBS, COST, DONE, EPISODE = (
    "observation", "action", ("next", "observation"), ("next", "cost"), ("next", "done"), "episode"
)
REQUIRED_KEYS = (OBS, ACTION, NEXT_OBS, COST, DONE, EPISODE)
_RESERVED_META = (
    "format_version", "alpha", "scaler", "held_fraction", "split_seed", "counts", "content_hash", "files",
    "obs_dim", "action_dim", "zero_risk",
)


class DatasetError(ValueError):
    """A dataset on disk that is missing, truncated, corrupted or of another format version."""


def _key_name(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else ".".join(key)


def _key_file(key: str | tuple[str, ...]) -> str:
    """Path of a leaf's file inside a ``td.memmap`` directory (tensordict nests sub-dicts as folders)."""
    parts = (key,) if isinstance(key, str) else key
    return "/".join(parts) + ".memmap"


# ----------------------------------------------------------------------------------------- validation


def _validate_transitions(transitions: TensorDictBase) -> tuple[Tensor, Tensor]:
    """Check the TorchRL trajectory layout; return per-trajectory (starts, lengths), int64 [E]."""
    if not isinstance(transitions, TensorDictBase):
        raise TypeError(f"transitions must be a TensorDict, got {type(transitions).__name__}")
    if transitions.batch_dims != 1 or transitions.batch_size[0] == 0:
        raise ValueError(f"transitions must be a non-empty flat TensorDict [N], got {transitions.batch_size}")
    missing = [_key_name(k) for k in REQUIRED_KEYS if k not in transitions.keys(include_nested=True)]
    if missing:
        raise ValueError(f"transitions lack the keys {missing}")
    if "delta" in transitions.keys():
        raise ValueError("transitions already carry 'delta': write_dataset computes it from the costs")
    n = transitions.batch_size[0]
    obs, next_obs, action = transitions[OBS], transitions[NEXT_OBS], transitions[ACTION]
    for key, t in ((OBS, obs), (NEXT_OBS, next_obs), (ACTION, action)):
        if t.ndim != 2 or not t.is_floating_point():
            raise ValueError(f"{_key_name(key)} must be float [N, dim], got {t.dtype} {list(t.shape)}")
    if next_obs.shape != obs.shape:
        raise ValueError(f"next.observation {list(next_obs.shape)} and observation {list(obs.shape)} differ")
    for key, dtype_ok, what in ((COST, torch.is_floating_point, "float"),
                                (DONE, lambda t: t.dtype == torch.bool, "bool")):
        t = transitions[key]
        if t.shape != (n, 1) or not dtype_ok(t):
            raise ValueError(f"{_key_name(key)} must be {what} [N, 1], got {t.dtype} {list(t.shape)}")
    for key, t in transitions.items(include_nested=True, leaves_only=True):
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise ValueError(f"{_key_name(key)} contains NaN or inf")
    if (transitions[COST] < 0).any():
        raise ValueError(f"next.cost must be non-negative, got a minimum of {transitions[COST].min().item()}")

    episode = transitions[EPISODE]
    if episode.shape != (n,) or episode.dtype != torch.int64:
        raise ValueError(f"episode must be an int64 tensor [N], got {episode.dtype} {tuple(episode.shape)}")
    steps = episode[1:] - episode[:-1]
    if episode[0] != 0 or ((steps != 0) & (steps != 1)).any():
        bad = int(((steps != 0) & (steps != 1)).nonzero()[0]) + 1 if episode[0] == 0 else 0
        raise ValueError(
            f"episode ids must be contiguous and sorted 0..E-1 (trajectory layout); step {bad} has id "
            f"{int(episode[bad])} after {int(episode[bad - 1]) if bad else 'the start'}"
        )
    lengths = torch.bincount(episode)
    starts = torch.cumsum(lengths, 0) - lengths

    done = transitions[DONE].reshape(-1)
    is_last = torch.zeros(n, dtype=torch.bool, device=done.device)
    is_last[starts + lengths - 1] = True
    if not done[is_last].all():
        e = int((~done[is_last]).nonzero()[0])
        raise ValueError(f"next.done is False at the last step of episode {e}")
    if done[~is_last].any():
        t = int((done & ~is_last).nonzero()[0])
        raise ValueError(f"next.done is True at step {t}, inside episode {int(episode[t])} (not its end)")
    # Within an episode, next.observation[t] is observation[t + 1]: catches off-by-one layouts.
    inner = ~is_last[:-1]
    mismatch = (next_obs[:-1][inner] != obs[1:][inner]).any(-1)
    if mismatch.any():
        t = int(inner.nonzero()[mismatch.nonzero()[0]])
        raise ValueError(f"next.observation at step {t} differs from observation at step {t + 1} "
                         f"in episode {int(episode[t])}")
    return starts, lengths


def _split_trajectories(risk_level: Tensor, held_fraction: float, seed: int) -> Tensor:
    """Held-out mask [E]: ``held_fraction`` of each risk level's trajectories, at random (stratified)."""
    n_traj = risk_level.numel()
    if n_traj < 2:
        raise ValueError(f"need at least 2 trajectories to split into train and held-out, got {n_traj}")
    generator = torch.Generator().manual_seed(int(seed))
    held = torch.zeros(n_traj, dtype=torch.bool)
    for level in torch.unique(risk_level):
        ids = (risk_level == level).nonzero().reshape(-1)
        n_held = round(held_fraction * ids.numel())
        held[ids[torch.randperm(ids.numel(), generator=generator)[:n_held]]] = True
    # Rounding per level can empty a split on tiny datasets; move one trajectory over if so.
    if not held.any():
        held[torch.randint(n_traj, (1,), generator=generator)] = True
    if held.all():
        held[torch.randint(n_traj, (1,), generator=generator)] = False
    return held


# ----------------------------------------------------------------------------------------- hashing


def _file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _split_hash(files: dict[str, dict[str, Any]]) -> str:
    listing = json.dumps({name: entry["sha256"] for name, entry in sorted(files.items())}, sort_keys=True)
    return hashlib.sha256(listing.encode()).hexdigest()


def _save_split(directory: Path, steps: TensorDict, traj: TensorDict) -> dict[str, dict[str, Any]]:
    """memmap both tables under ``directory``; return {relative file path: shape, dtype, nbytes, sha256}."""
    files: dict[str, dict[str, Any]] = {}
    for part, td in (("steps", steps), ("traj", traj)):
        td.memmap(directory / part)
        for key, t in td.items(include_nested=True, leaves_only=True):
            rel = f"{part}/{_key_file(key)}"
            file = directory / rel
            if not file.is_file():
                raise RuntimeError(f"tensordict did not write {file} where expected")
            nbytes = t.numel() * t.element_size()
            files[rel] = {"shape": list(t.shape), "dtype": str(t.dtype).removeprefix("torch."),
                          "nbytes": nbytes, "sha256": _file_sha256(file)}
    return files


# ----------------------------------------------------------------------------------------- writing


def _check_write_options(alpha: float, held_fraction: float, scaler: str | DeltaScaler,
                         metadata: dict[str, Any] | None) -> tuple[DeltaScaler, dict[str, Any]]:
    """Refuse bad options of :func:`write_dataset`; the scaler (made from a kind name) and the metadata."""
    if not 0.0 < float(alpha) < 1.0:
        raise ValueError(f"CVaR level alpha must lie in (0, 1), got {alpha}")
    if not 0.0 < float(held_fraction) < 1.0:
        raise ValueError(f"held_fraction must lie in (0, 1), got {held_fraction}")
    scaler = DeltaScaler(scaler) if isinstance(scaler, str) else scaler
    if not isinstance(scaler, DeltaScaler):
        raise TypeError(f"scaler must be a kind name or a DeltaScaler, got {type(scaler).__name__}")
    metadata = dict(metadata or {})
    clash = sorted(set(metadata) & set(_RESERVED_META))
    if clash:
        raise ValueError(f"metadata keys {clash} are reserved for write_dataset's own fields")
    try:
        json.dumps(metadata)
    except (TypeError, ValueError) as e:
        raise ValueError(f"metadata must be JSON-serialisable: {e}") from None
    return scaler, metadata


def _check_risk_level(risk_level: Tensor, n_traj: int) -> Tensor:
    """One finite risk level per trajectory, on the CPU, as int64 / float32 / float64."""
    risk_level = torch.as_tensor(risk_level).to("cpu")
    if risk_level.shape != (n_traj,):
        raise ValueError(f"risk_level must be [{n_traj}] (one per episode), not {list(risk_level.shape)}")
    if risk_level.is_floating_point() and not torch.isfinite(risk_level).all():
        raise ValueError("risk_level contains NaN or inf")
    if risk_level.dtype not in (torch.int64, torch.float32, torch.float64):
        risk_level = risk_level.to(torch.float32)
    return risk_level


def _split_rows(transitions: TensorDictBase, starts: Tensor, lengths: Tensor, ids: Tensor,
                per_trajectory: dict[str, Tensor]) -> tuple[TensorDictBase, TensorDict]:
    """The steps [n] of trajectories ``ids`` (renumbered 0..len(ids)-1, each step labelled with its
    trajectory's Δ) and their per-trajectory table [len(ids)]: start, length, cvar, delta, risk_level,
    source_episode."""
    split_lengths = lengths[ids]
    split_starts = torch.cumsum(split_lengths, 0) - split_lengths
    # Steps of the chosen trajectories, in order: start of each + arange within it.
    within = torch.arange(int(split_lengths.sum()))
    within -= torch.repeat_interleave(split_starts, split_lengths)
    step_index = torch.repeat_interleave(starts[ids], split_lengths) + within
    steps = transitions[step_index]
    steps[EPISODE] = torch.repeat_interleave(torch.arange(ids.numel()), split_lengths)
    steps["delta"] = torch.repeat_interleave(per_trajectory["delta"][ids], split_lengths)[:, None]
    traj = TensorDict(
        {"start": split_starts, "length": split_lengths, "cvar": per_trajectory["cvar"][ids],
         "delta": per_trajectory["delta"][ids], "risk_level": per_trajectory["risk_level"][ids],
         "source_episode": ids},
        batch_size=[ids.numel()],
    )
    return steps, traj


def write_dataset(
    path: str | os.PathLike,
    transitions: TensorDictBase,
    risk_level: Tensor,
    *,
    alpha: float = 0.9,
    scaler: str | DeltaScaler = "quantile",
    held_fraction: float = 0.1,
    seed: int = 0,
    metadata: dict[str, Any] | None = None,
    overwrite: bool = False,
    zero_risk: str = "lowest",
) -> Path:
    """Label, split and store ``transitions`` as a dataset directory at ``path``; return the path.

    Args:
        transitions: flat TensorDict [N] in TorchRL trajectory layout (observation, action,
            ("next", "observation"), ("next", "cost") [N, 1], ("next", "done") [N, 1], episode [N] int64
            sorted and contiguous 0..E-1); extra keys are kept.
        risk_level: [E] the risk weight (or level) each trajectory was collected with.
        alpha: CVaR level.
        scaler: a Δ scaler kind (``"quantile"``, ``"minmax"``, ``"clipped"``) or a ``DeltaScaler``: an
            unfitted one is fitted on this training split; a fitted one is used as it is, so the labels are
            on another dataset's scale (e.g. the one a checkpoint was trained on, for a new support set).
        held_fraction: fraction of each risk level's trajectories held out (the decoding support D_held).
        seed: seed of the train/held split.
        metadata: JSON-serialisable facts (env, map, seeds, risk weights, ...), merged into meta.json.
        overwrite: replace an existing dataset at ``path`` (only once the new one is complete).
        zero_risk: the label of a trajectory of zero CVaR, "lowest" (0) or "uniform" (drawn from [0, 1],
            seeded by ``seed``; the scaler then fits the others): see
            :func:`~momo_rl.data.scaler.preference_labels`.
    """
    scaler, metadata = _check_write_options(alpha, held_fraction, scaler, metadata)
    transitions = transitions.to("cpu")
    starts, lengths = _validate_transitions(transitions)
    risk_level = _check_risk_level(risk_level, lengths.numel())

    cvar = segment_cvar(transitions[COST].reshape(-1), lengths, alpha).to(torch.float32)
    held = _split_trajectories(risk_level, float(held_fraction), seed)
    delta = preference_labels(cvar, ~held, scaler, zero_risk, seed)

    path = Path(path)
    meta: dict[str, Any] = {
        **metadata,
        "format_version": FORMAT_VERSION,
        "alpha": float(alpha),
        "scaler": scaler.state_dict(),
        "zero_risk": zero_risk,
        "held_fraction": float(held_fraction),
        "split_seed": int(seed),
        "obs_dim": int(transitions[OBS].shape[-1]),
        "action_dim": int(transitions[ACTION].shape[-1]),
        "counts": {}, "content_hash": {}, "files": {},
    }
    labels = {"cvar": cvar, "delta": delta, "risk_level": risk_level}
    with atomic_directory(path, overwrite) as tmp:
        for split, ids in (("train", (~held).nonzero().reshape(-1)), ("held", held.nonzero().reshape(-1))):
            _store_split(tmp, split, _split_rows(transitions, starts, lengths, ids, labels), meta)
        atomic_write_json(tmp / META_FILE, meta)
        mark_output(tmp, DATASET_PROGRAM)
    return path


def _store_split(root: Path, split: str, rows: tuple[TensorDictBase, TensorDictBase],
                 meta: dict[str, Any]) -> None:
    """Save one split's steps and trajectories under ``root/split``; record its files, hash and counts."""
    steps, traj = rows
    files = _save_split(root / split, steps, traj)
    meta["files"][split] = files
    meta["content_hash"][split] = _split_hash(files)
    meta["counts"][split] = {"trajectories": int(traj.batch_size[0]), "transitions": int(steps.batch_size[0])}


# ----------------------------------------------------------------------------------------- loading


@dataclasses.dataclass
class OfflineDataset:
    """One split of a dataset: per-step ``td`` [N], per-trajectory ``traj`` [E], and what labelled them."""

    td: TensorDictBase
    traj: TensorDictBase
    meta: dict[str, Any]
    scaler: DeltaScaler
    content_hash: str
    split: str = "train"
    path: Path | None = None

    def __len__(self) -> int:
        return self.td.batch_size[0]

    @property
    def num_trajectories(self) -> int:
        return self.traj.batch_size[0]

    @property
    def device(self) -> torch.device:
        return self.td.device if self.td.device is not None else torch.device("cpu")

    def to(self, device: str | torch.device) -> OfflineDataset:
        """A copy on ``device`` (the CPU memmap stays untouched)."""
        return dataclasses.replace(self, td=self.td.to(device), traj=self.traj.to(device))


def _make_hint(path: Path) -> str:
    """The command that makes a dataset at ``path`` (the recipe of its name when there is one)."""
    from momo_rl.config import CONFIG_DIR

    recipe = CONFIG_DIR / "datasets" / f"{path.name}.yaml"
    name = recipe.stem if recipe.is_file() else "<map>"
    command = f"python datasets/generate.py --config configs/datasets/{name}.yaml"
    return command if path.as_posix() == f"data/{name}" else f"{command} out={path}"


def _read_meta(path: Path) -> dict[str, Any]:
    meta_file = path / META_FILE
    if not path.exists():
        raise DatasetError(f"no dataset directory at {path} (make it with: {_make_hint(path)})")
    if not path.is_dir():
        raise DatasetError(f"{path} is a file, not a dataset directory (give the folder holding meta.json)")
    if not meta_file.is_file():
        raise DatasetError(f"dataset metadata missing: {meta_file}")
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"dataset metadata {meta_file} is not valid JSON: {e}") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{meta_file}: dataset format version {meta.get('format_version')!r} unsupported "
                           f"(this code reads version {FORMAT_VERSION}); regenerate the dataset")
    return meta


def _check_files(split_dir: Path, files: dict[str, dict[str, Any]], verify: bool) -> None:
    for rel, entry in sorted(files.items()):
        file = split_dir / rel
        if not file.is_file():
            raise DatasetError(f"dataset file missing: {file}")
        size = file.stat().st_size
        if size != entry["nbytes"]:
            raise DatasetError(f"dataset file {file} has {size} bytes, not {entry['nbytes']} (truncated)")
        if verify and _file_sha256(file) != entry["sha256"]:
            raise DatasetError(f"dataset file {file} is corrupted: its content hash does not match meta.json")


def _load_table(directory: Path, files: dict[str, dict[str, Any]], part: str) -> TensorDict:
    """Map every array file of ``directory/part`` privately (copy-on-write): zero copy, lazily paged in, and
    an in-place edit of a loaded tensor never reaches the file on disk."""
    entries = {rel: entry for rel, entry in files.items() if rel.startswith(f"{part}/")}
    if not entries:
        raise DatasetError(f"meta.json lists no arrays under {directory / part}")
    leaves: dict[tuple[str, ...], Tensor] = {}
    for rel, entry in sorted(entries.items()):
        dtype = getattr(torch, entry["dtype"], None)
        if not isinstance(dtype, torch.dtype):
            raise DatasetError(f"meta.json gives {directory / rel} an unknown dtype {entry['dtype']!r}")
        shape = torch.Size(entry["shape"])
        if shape.numel() * dtype.itemsize != entry["nbytes"]:
            raise DatasetError(f"meta.json is inconsistent for {directory / rel}: shape, dtype, size differ")
        key = tuple(rel.removeprefix(f"{part}/").removesuffix(".memmap").split("/"))
        leaves[key] = torch.from_file(str(directory / rel), shared=False, size=shape.numel(), dtype=dtype)
        leaves[key] = leaves[key].reshape(shape)
    batch = {t.shape[0] for t in leaves.values()}
    if len(batch) != 1:
        raise DatasetError(f"{directory / part}: arrays disagree on their first dimension {sorted(batch)}")
    td = TensorDict(batch_size=[batch.pop()], device="cpu")
    for key, t in leaves.items():
        td.set(key, t)
    return td


def _check_values(split_dir: Path, td: TensorDictBase, traj: TensorDictBase, full: bool) -> None:
    """Values, not only hashes: a dataset whose hashes were rewritten to match bad data is still refused.

    Always (per trajectory, cheap): the trajectory table's keys, its lengths tiling the steps, finite CVaR
    and Δ in [0, 1]. With ``full``, per step: every float array finite, costs >= 0, Δ in [0, 1]."""
    def bad(what: str) -> DatasetError:
        return DatasetError(f"{split_dir}: {what} (the dataset is corrupt; regenerate it)")

    missing = [k for k in ("start", "length", "cvar", "delta") if k not in traj.keys()]
    missing += [_key_name(k) for k in (*REQUIRED_KEYS, "delta") if k not in td.keys(include_nested=True)]
    if missing:
        raise bad(f"arrays {missing} missing")
    start, length = traj["start"], traj["length"]
    tiled = int(length.sum()) == len(td) and torch.equal(start, length.cumsum(0) - length)
    if (length < 1).any() or not tiled:
        raise bad(f"trajectory starts and lengths do not tile its {len(td)} steps")
    for key in ("cvar", "delta"):
        if not torch.isfinite(traj[key]).all():
            raise bad(f"trajectory {key} holds NaN or inf")
    if not ((traj["delta"] >= 0) & (traj["delta"] <= 1)).all():
        raise bad("trajectory Δ outside [0, 1]")
    if not full:
        return
    for key, t in td.items(include_nested=True, leaves_only=True):
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise bad(f"{_key_name(key)} holds NaN or inf")
    if (td[COST] < 0).any():
        raise bad("next.cost holds negative costs")
    delta = td["delta"]
    if not ((delta >= 0) & (delta <= 1)).all():
        raise bad("Δ outside [0, 1]")
    if not torch.equal(delta.reshape(-1), torch.repeat_interleave(traj["delta"], length)):
        raise bad("per-step Δ differs from its trajectory's Δ")
    if not torch.equal(td[EPISODE], torch.repeat_interleave(torch.arange(len(length)), length)):
        raise bad("episode ids do not match the trajectory table")


def load_dataset(
    path: str | os.PathLike, split: str = "train", device: str | torch.device = "cpu", verify: bool = True
) -> OfflineDataset:
    """Open one split of a dataset written by :func:`write_dataset`.

    On CPU the tables are memory-mapped copy-on-write (zero copy; writing into them never changes the
    files); another device gets a copy. The folders are also plain ``td.memmap`` dumps, so
    ``TensorDict.load_memmap(path / split / "steps")`` opens them the TorchRL way (writable). File sizes,
    shapes and dtypes are always checked against meta.json; ``verify`` also re-hashes every array file
    (about a second per GB) and checks every step's values (finite, costs >= 0, Δ in [0, 1] and equal to
    its trajectory's); the trajectory table is always checked (lengths tile the steps, finite CVaR, Δ in
    [0, 1]). Problems raise :class:`DatasetError` naming the file.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    path = Path(path)
    meta = _read_meta(path)
    try:
        files = meta["files"][split]
        content_hash = meta["content_hash"][split]
        scaler = DeltaScaler.from_state_dict(meta["scaler"])
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{path / META_FILE} is incomplete or corrupt ({e!r})") from None
    split_dir = path / split
    _check_files(split_dir, files, verify)
    if verify and _split_hash(files) != content_hash:
        raise DatasetError(f"{path / META_FILE}: the {split} content hash does not match its file table")
    td = _load_table(split_dir, files, "steps")
    traj = _load_table(split_dir, files, "traj")
    _check_values(split_dir, td, traj, full=verify)
    dataset = OfflineDataset(td=td, traj=traj, meta=meta, scaler=scaler, content_hash=content_hash,
                             split=split, path=path)
    return dataset if torch.device(device) == torch.device("cpu") else dataset.to(device)
