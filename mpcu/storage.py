"""Every file the core writes: datasets and checkpoints, each written atomically.

A write goes to a temporary file beside its target and is renamed over it only when complete,
so an interrupted or failed run never leaves a half-written file under the target's name.

Dataset format 2 (``.npz``, uncompressed, readable with plain ``numpy.load``):

=================  ====================  ===================================================
key                shape, dtype          meaning
=================  ====================  ===================================================
``states``         [S, T+1, N, F] f4     object states at the control rate (:mod:`mpcu.state`)
``action``         [S, H, A] f4          each scenario's action (the scene's action space)
``layout.<name>``  [S, width] f8         the scene's layout arrays (``ball``, ``tower``;
                                         ``joints``, ``sphere``...), one key per field
``meta``           [] str                JSON: format, env, seed, n, control_dt, horizon,
                                         ``action_space``, ``layout_fields``, ``rows``
=================  ====================  ===================================================

Format 1 (the towers' first release: ``action [S, A]``, ``ball``, ``tower``) is refused with a
message saying to regenerate.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mpcu.envs.base import Layout
from mpcu.learn.model_config import ModelConfig
from mpcu.learn.models import CuriosityModel, TrainedModels, make_dynamics

if TYPE_CHECKING:
    from mpcu.learn.train import TrainState
from mpcu.state import FloatArray

DATASET_FORMAT = 2
LAYOUT_PREFIX = "layout."
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # fixed timestamps: the same seed gives the same bytes


class DatasetError(ValueError):
    """A dataset file is missing, unreadable or not in the documented format."""


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not match its config."""


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it over ``target`` on success only."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o644)
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, target)
    finally:
        tmp_path.unlink(missing_ok=True)


def remove_scratch(folder: str | os.PathLike[str]) -> list[str]:
    """Delete what a killed writer left in ``folder``: :func:`atomic_path` temporaries and dataset scratch.

    Both are named ``.<target>.<random>`` (the only dot-files this module makes); finished files are untouched.

    Returns:
        The names removed.
    """
    removed: list[str] = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        if entry.name.startswith(".") and entry.name.count(".") >= 2:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            removed.append(entry.name)
    return sorted(removed)


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def config_json(config: Any) -> dict[str, Any]:
    """A config dataclass as the JSON it is written as (tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))  # type: ignore[no-any-return]


def config_differences(stored: Any, config: Any, mine: dict[str, Any] | None = None) -> list[str]:
    """The fields in which ``stored``, a config written earlier as JSON, is not ``config`` (written as ``mine``, by
    default its :func:`config_json`); every field when ``stored`` is no JSON object. A field the class gained since
    reads as its default: a run made before the field existed ran as its default does (every new config field
    keeps the old behaviour there), so it resumes."""
    mine = config_json(config) if mine is None else mine
    if not isinstance(stored, dict):
        return sorted(mine)
    defaults = config_json_defaults(type(config))
    return sorted(k for k in set(mine) | set(stored)
                  if not (k in stored and k in mine and stored[k] == mine[k])
                  and not (k not in stored and k in defaults and defaults[k] == mine[k]))


def same_config(stored: Any, config: Any, mine: dict[str, Any] | None = None) -> bool:
    """Whether ``stored`` is ``config`` (:func:`config_differences` finds none)."""
    return not config_differences(stored, config, mine)


def config_json_defaults(cls: type) -> dict[str, Any]:
    """The JSON of each field of dataclass ``cls`` that has a default: what a config stored before the field existed
    ran as. A field whose default is resolved on construction (``None``: a scene's or a model kind's) ran as the
    value the class's ``FORMER`` mapping gives it, when it has one."""
    fields = dataclasses.fields(cls)
    defaults = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    defaults |= {f.name: f.default_factory() for f in fields if f.default_factory is not dataclasses.MISSING}
    defaults |= getattr(cls, "FORMER", {})
    return json.loads(json.dumps(defaults))  # type: ignore[no-any-return]


class DatasetWriter:
    """Streams a dataset to disk chunk by chunk, so memory stays bounded by one chunk.

    Each array's chunks go to a raw scratch file; :meth:`finish` streams them into the
    ``.npz`` (one stored zip member per array) and renames it into place.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._scratch = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))
        self._meta: dict[str, tuple[tuple[int, ...], np.dtype[Any]]] = {}

    def append(self, name: str, chunk: np.ndarray[Any, Any]) -> None:
        """Append ``chunk`` along axis 0 of array ``name``."""
        chunk = np.ascontiguousarray(chunk)
        if name in self._meta:
            shape, dtype = self._meta[name]
            if chunk.shape[1:] != shape[1:] or chunk.dtype != dtype:
                raise ValueError(f"chunk of {name} has shape {chunk.shape}, {chunk.dtype}; expected {shape}, {dtype}")
            self._meta[name] = ((shape[0] + chunk.shape[0], *shape[1:]), dtype)
        else:
            self._meta[name] = (chunk.shape, chunk.dtype)
        with open(self._scratch / name, "ab") as f:
            f.write(chunk.tobytes())

    def finish(self, meta: dict[str, Any]) -> None:
        """Write the ``.npz`` with every array plus ``meta`` (JSON) and rename it into place."""
        try:
            with atomic_path(self.path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name, (shape, dtype) in self._meta.items():
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
                    with zf.open(info, "w", force_zip64=True) as member, open(self._scratch / name, "rb") as raw:
                        header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
                        np.lib.format.write_array_header_2_0(member, header)
                        shutil.copyfileobj(raw, member, length=16 << 20)
                buf = io.BytesIO()
                np.save(buf, np.array(json.dumps(meta, sort_keys=True)))
                zf.writestr(zipfile.ZipInfo("meta.npy", date_time=_ZIP_EPOCH), buf.getvalue())
        finally:
            self.abort()

    def abort(self) -> None:
        """Drop the scratch files (the target is untouched)."""
        shutil.rmtree(self._scratch, ignore_errors=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Dataset:
    """A generated dataset in memory; see the module docstring for the fields."""

    states: FloatArray
    """``[S, T + 1, N, F]``."""
    action: FloatArray
    """``[S, H, A]``."""
    layout: Layout
    """The scene's named layout arrays, ``[S, width]`` each."""
    meta: dict[str, Any]

    def __len__(self) -> int:
        return int(self.states.shape[0])


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Read a dataset written by ``mpcu generate``.

    Raises:
        DatasetError: the file is missing, corrupt or lacks a documented key.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = {"states", "action", "meta"} - set(npz.files)
            if missing:
                raise DatasetError(f"dataset {path} lacks {', '.join(sorted(missing))}")
            meta = json.loads(str(npz["meta"]))
            if not isinstance(meta, dict) or meta.get("format") != DATASET_FORMAT:
                version = meta.get("format") if isinstance(meta, dict) else None
                raise DatasetError(f"dataset {path} has format {version!r}; this version reads {DATASET_FORMAT} "
                                   "(regenerate it with `mpcu generate`)")
            fields = {k[len(LAYOUT_PREFIX):] for k in npz.files if k.startswith(LAYOUT_PREFIX)}
            expected = set(meta.get("layout_fields", {}))
            if fields != expected:
                raise DatasetError(f"dataset {path} has layout arrays {sorted(fields)}, "
                                   f"its meta says {sorted(expected)}")
            data = Dataset(states=npz["states"], action=npz["action"],
                           layout=Layout({f: npz[LAYOUT_PREFIX + f] for f in sorted(fields)}), meta=meta)
    except DatasetError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, json.JSONDecodeError, EOFError) as exc:
        raise DatasetError(f"dataset {path} is unreadable: {exc}") from exc
    n = len(data)
    space = meta.get("action_space", {})
    if (data.states.ndim != 4 or data.action.ndim != 3 or data.action.shape[0] != n or len(data.layout) != n
            or list(data.action.shape[1:]) != [space.get("horizon"), space.get("dim")]):
        raise DatasetError(f"dataset {path} has inconsistent array shapes")
    return data


CHECKPOINT_FORMAT = 2
"""2: actions ``[B, H, A]`` scaled per dimension, per-row length units, per-window curiosity. The dynamics
architecture is ``model_config.kind`` (``mlp`` where a checkpoint predates the field)."""
PRESET_DIR = Path(__file__).parent / "presets"


def default_run_dir(env: str) -> Path:
    """Where the shipped default model of scene ``env`` lives."""
    return PRESET_DIR / env


def save_run(
    run_dir: str | os.PathLike[str],
    models: TrainedModels,
    *,
    history: list[dict[str, float]] | None = None,
    summary: dict[str, float] | None = None,
) -> None:
    """Write ``model.pt`` (weights) and ``config.json`` (configs, provenance) into ``run_dir``.

    ``config.json`` is written last, so a run directory with one is complete.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": CHECKPOINT_FORMAT,
        "env": models.env,
        "model_config": dataclasses.asdict(models.config),
        "dynamics": models.dynamics.state_dict(),
        "curiosity": models.curiosity.state_dict(),
    }
    with atomic_path(run_dir / "model.pt") as tmp:
        torch.save(blob, tmp)
    if history is not None:
        write_json(run_dir / "metrics.json", {"history": history, "summary": summary or {}})
    write_json(run_dir / "config.json", {
        "format": CHECKPOINT_FORMAT,
        "env": models.env,
        "model_config": dataclasses.asdict(models.config),
        "meta": models.meta,
        "summary": summary or {},
    })


def load_run(run_dir: str | os.PathLike[str]) -> TrainedModels:
    """Load a run directory written by :func:`save_run`, building the dynamics architecture its config names.

    Raises:
        CheckpointError: missing files, a corrupt file, or weights that do not match the config.
    """
    run_dir = Path(run_dir)
    config_path, weights_path = run_dir / "config.json", run_dir / "model.pt"
    for p in (config_path, weights_path):
        if not p.is_file():
            raise CheckpointError(f"checkpoint {run_dir}: {p.name} is missing")
    try:
        config = json.loads(config_path.read_text())
        blob = torch.load(weights_path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise CheckpointError(f"checkpoint {run_dir} is unreadable: {type(exc).__name__}: {exc}") from exc
    if not isinstance(config, dict) or not isinstance(blob, dict):
        raise CheckpointError(f"checkpoint {run_dir} is not a run directory")
    if config.get("format") != CHECKPOINT_FORMAT or blob.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {run_dir} has format {config.get('format')!r}; this version reads "
                              f"{CHECKPOINT_FORMAT} (retrain it with `mpcu train`)")
    if (json.loads(json.dumps(blob.get("model_config"))) != config.get("model_config")
            or blob.get("env") != config.get("env")):
        raise CheckpointError(f"checkpoint {run_dir}: model.pt does not match config.json")
    try:
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in config["model_config"].items()}
        model_cfg = ModelConfig(**fields)
        dyn, cur = make_dynamics(model_cfg), CuriosityModel(model_cfg)
        dyn.load_state_dict(blob["dynamics"])
        cur.load_state_dict(blob["curiosity"])
    except (TypeError, KeyError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {run_dir}: weights do not fit the config: {exc}") from exc
    dyn.eval()
    cur.eval()
    return TrainedModels(dynamics=dyn, curiosity=cur, env=str(config["env"]), meta=dict(config.get("meta", {})))


def save_train_state(path: str | os.PathLike[str], state: TrainState) -> None:
    """Write a resumable training state, atomically."""
    with atomic_path(path) as tmp:
        torch.save(dataclasses.asdict(state), tmp)


def load_train_state(path: str | os.PathLike[str]) -> TrainState:
    """Read a state written by :func:`save_train_state`.

    Raises:
        CheckpointError: missing or unreadable.
    """
    from mpcu.learn.train import TrainState  # train imports this module

    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        return TrainState(**blob)
    except FileNotFoundError as exc:
        raise CheckpointError(f"training state {path} does not exist") from exc
    except Exception as exc:
        raise CheckpointError(f"training state {path} is unreadable: {type(exc).__name__}: {exc}") from exc
