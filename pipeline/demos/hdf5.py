"""Demonstrations on disk, in LIBERO's own HDF5 layout: write, merge and read demo files.

One file holds the demos of one task (``<task_name>_demo.hdf5``, as LIBERO names them)::

    data                         attrs: problem_info (JSON: problem_name, domain_name,
                                        language_instruction), env_name, env_args (JSON),
                                        bddl_file_name, bddl_file_content, macros_image_convention,
                                        num_demos, total (frames over all demos)
                                        + ours: rwla_format, suite, task_name, generation (JSON)
    data/demo_<i>                attrs: num_samples, init_state (= states[0])
                                        + ours: init_state_index, suite, task_name, language,
                                        expert_seed, dart_noise_std
    data/demo_<i>/actions        (T, 7)  float64, the expert's clean action (the label)
    data/demo_<i>/states         (T, S)  float64, flattened MuJoCo state before action t
    data/demo_<i>/rewards        (T,)    uint8, 1 on the last step (LIBERO's convention)
    data/demo_<i>/dones          (T,)    uint8, 1 on the last step
    data/demo_<i>/executed_actions (T, 7) ours: the action actually executed (clean + DART noise)
    data/demo_<i>/model_body_pos (B, 3), model_body_quat (B, 4)  ours: the model's body poses
                                 (LIBERO re-samples fixture poses into the model at each reset)
    data/demo_<i>/obs/agentview_rgb, eye_in_hand_rgb   (T, H, W, 3) uint8, raw render orientation
    data/demo_<i>/obs/joint_states (T, 7), gripper_states (T, 2), ee_pos (T, 3), ee_ori (T, 3),
                     ee_states (T, 6) = [ee_pos, ee_ori]                         float64

Observation t is what the env shows in ``states[t]``; ``actions[t]`` is taken from there (LIBERO's
and robomimic's alignment).  ``read_demo_file`` reads these files and official LIBERO files (which
lack our attributes, and some lack ``ee_pos``/``ee_ori``: those are derived from ``ee_states``).
Every failure to read is a ``DemoFileError`` naming the file, the demo and the key.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from pipeline.core.errors import DemoFileError, ValidationError
from pipeline.demos.types import IMAGE_FIELDS, LOW_DIM_WIDTHS, Demo, DemoFileMeta, DemoIndexEntry, default_meta
from pipeline.sim.suites import DIFFERENT_SCENES, DIFFERENT_SCENES_TASKS

#: Version of our additions to LIBERO's layout (attribute ``data.attrs["rwla_format"]``).
FORMAT_VERSION = 1
#: robosuite's image convention for raw renders (``robosuite.macros.IMAGE_CONVENTION``): upside down.
IMAGE_CONVENTION = "opengl"
_DEMO_KEY = re.compile(r"^demo_(\d+)$")


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def write_demo_file(
    path: str | os.PathLike,
    demos: list[Demo],
    meta: DemoFileMeta | None = None,
    *,
    compression: str | None = "gzip",
) -> Path:
    """Write ``demos`` (one task) to ``path`` atomically: a temp file in the same directory, fsync,
    then ``os.replace``.  A crash at any point leaves either no file or the previous complete one.

    Demos are written as ``demo_0..demo_{n-1}`` in the given order.  ``compression`` ("gzip", "lzf"
    or None) applies to the image datasets; h5py (and LIBERO's loaders) decompress transparently.
    Every dataset carries a Fletcher-32 checksum, so corrupted bytes fail loudly on read.
    """
    path = Path(path)
    if not demos:
        raise ValidationError(f"{path}: refusing to write a demo file with no demos")
    meta = meta or default_meta(demos)
    for i, demo in enumerate(demos):
        demo.validate()
        if (demo.suite, demo.task_name) != (meta.suite, meta.task_name):
            raise ValidationError(
                f"{path}: demo {i} is of {demo.suite}/{demo.task_name}, the file of {meta.suite}/{meta.task_name}"
            )
    with _atomic_h5(path) as f:
        data = _write_header(f, meta)
        for i, demo in enumerate(demos):
            _write_demo_group(data.create_group(f"demo_{i}"), demo, compression)
        _write_totals(data, [len(d) for d in demos])
    return path


def merge_demo_files(sources: list[tuple[str | os.PathLike, str]], path: str | os.PathLike, meta: DemoFileMeta) -> Path:
    """Write the demos ``(file, key)`` of ``sources``, in that order, as ``demo_0..`` of a new file
    at ``path`` (atomic, like ``write_demo_file``).  Groups are copied as stored (compressed
    chunks, attributes), so no demo is decoded or held in memory."""
    path = Path(path)
    if not sources:
        raise ValidationError(f"{path}: refusing to write a demo file with no demos")
    with _atomic_h5(path) as f:
        data = _write_header(f, meta)
        lengths = []
        for i, (src_path, key) in enumerate(sources):
            with DemoFileReader(src_path) as reader:
                entry = next((e for e in reader.index() if e.key == key), None)
                if entry is None:
                    raise DemoFileError(f"{src_path}: no demo {key!r} to merge")
                source_file: h5py.File = reader._file
                source_file.copy(source_file[f"data/{key}"], data, name=f"demo_{i}")
                lengths.append(entry.num_samples)
        _write_totals(data, lengths)
    return path


@contextlib.contextmanager
def _atomic_h5(path: Path) -> Iterator[Any]:
    """An h5py file open for writing under a temp name next to ``path``; renamed onto ``path`` only
    after it was closed and fsynced, deleted if anything fails."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp_name, default_file_mode())  # mkstemp makes 0600; a data file is shared
        with h5py.File(tmp_name, "w") as f:
            yield f
        with open(tmp_name, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    _fsync_dir(path.parent)


def default_file_mode() -> int:
    """0666 minus the process umask: the mode ``open()`` would give a new file."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; not every filesystem lets a directory be opened.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_header(f, meta: DemoFileMeta):
    problem_info = {
        "problem_name": meta.problem_name,
        "domain_name": meta.domain_name,
        "language_instruction": meta.language,
    }
    data = f.create_group("data")
    data.attrs["problem_info"] = json.dumps(problem_info)
    data.attrs["env_name"] = meta.env_name
    data.attrs["env_args"] = json.dumps(meta.env_args)
    data.attrs["bddl_file_name"] = meta.bddl_file_name
    data.attrs["bddl_file_content"] = meta.bddl_file_content
    data.attrs["macros_image_convention"] = IMAGE_CONVENTION
    data.attrs["rwla_format"] = FORMAT_VERSION
    data.attrs["suite"] = meta.suite
    data.attrs["task_name"] = meta.task_name
    data.attrs["generation"] = json.dumps(meta.generation, sort_keys=True)
    return data


def _write_totals(data, lengths: list[int]) -> None:
    data.attrs["num_demos"] = len(lengths)
    data.attrs["total"] = int(sum(lengths))


def _write_demo_group(group, demo: Demo, compression: str | None) -> None:
    n_steps = len(demo)
    last_step = np.zeros(n_steps, dtype=np.uint8)
    last_step[-1] = 1
    obs = group.create_group("obs")
    for name in IMAGE_FIELDS:
        images = getattr(demo, name)
        obs.create_dataset(
            name, data=images, compression=compression, chunks=(1, *images.shape[1:]), fletcher32=True
        )
    for name in LOW_DIM_WIDTHS:
        obs.create_dataset(name, data=getattr(demo, name), fletcher32=True)
    obs.create_dataset("ee_states", data=demo.ee_states, fletcher32=True)
    group.create_dataset("actions", data=demo.actions, fletcher32=True)
    group.create_dataset("states", data=demo.states, fletcher32=True)
    group.create_dataset("rewards", data=demo.rewards if demo.rewards is not None else last_step, fletcher32=True)
    group.create_dataset("dones", data=demo.dones if demo.dones is not None else last_step, fletcher32=True)
    if demo.executed_actions is not None:
        group.create_dataset("executed_actions", data=demo.executed_actions, fletcher32=True)
    if demo.model_body_pos is not None:
        group.create_dataset("model_body_pos", data=demo.model_body_pos, fletcher32=True)
        group.create_dataset("model_body_quat", data=demo.model_body_quat, fletcher32=True)
    group.attrs["num_samples"] = n_steps
    group.attrs["init_state"] = demo.states[0]
    group.attrs["suite"] = demo.suite
    group.attrs["task_name"] = demo.task_name
    group.attrs["language"] = demo.language
    group.attrs["init_state_index"] = -1 if demo.init_state_index is None else demo.init_state_index
    group.attrs["expert_seed"] = -1 if demo.expert_seed is None else demo.expert_seed
    group.attrs["dart_noise_std"] = np.nan if demo.dart_noise_std is None else demo.dart_noise_std


# --------------------------------------------------------------------------------------------
# Reading (ours and official LIBERO files)
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _as_demo_file_error(where: str) -> Iterator[None]:
    """h5py reports damaged files with whatever exception its C layer picked (OSError, KeyError,
    RuntimeError, ValueError, ...): turn them all into one DemoFileError naming the file and demo."""
    try:
        yield
    except (DemoFileError, ValidationError):
        raise
    except (OSError, KeyError, RuntimeError, ValueError, TypeError, UnicodeDecodeError) as exc:
        raise DemoFileError(f"{where}: cannot read (truncated or corrupt file?): {type(exc).__name__}: {exc}") from None


class DemoFileReader:
    """An open demo file: metadata up front, demos read one at a time (files can be GBs).

    >>> with DemoFileReader(path) as reader:
    ...     for demo in reader: ...
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._file = _open_h5(self.path)
        try:
            with _as_demo_file_error(str(self.path)):
                if "data" not in self._file:
                    raise DemoFileError(f"{self.path}: missing group 'data' (not a LIBERO demo file)")
                self._data = self._file["data"]
                self.keys: list[str] = _sorted_demo_keys(self.path, self._data)
                self.meta: DemoFileMeta = self._read_meta()
        except BaseException:
            self._file.close()
            raise

    def __enter__(self) -> "DemoFileReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._file.close()

    def __len__(self) -> int:
        return len(self.keys)

    def __iter__(self) -> Iterator[Demo]:
        for key in self.keys:
            yield self.read(key)

    def _read_meta(self) -> DemoFileMeta:
        attrs = self._data.attrs
        ours = "rwla_format" in attrs
        problem_info = _json_attr(self.path, attrs, "problem_info")
        if "language_instruction" not in problem_info:
            raise DemoFileError(f"{self.path}: data.attrs['problem_info'] has no 'language_instruction'")
        bddl_file_name = _str_attr(attrs.get("bddl_file_name", ""))
        task_name = _str_attr(attrs.get("task_name", "")) or _task_name_from_paths(self.path, bddl_file_name)
        suite = _str_attr(attrs.get("suite", "")) or _suite_from_paths(task_name, bddl_file_name)
        env_args = _json_attr(self.path, attrs, "env_args") if "env_args" in attrs else {}
        generation = _json_attr(self.path, attrs, "generation") if "generation" in attrs else {}
        return DemoFileMeta(
            language=str(problem_info["language_instruction"]),
            suite=suite,
            task_name=task_name,
            bddl_file_name=bddl_file_name,
            bddl_file_content=_str_attr(attrs.get("bddl_file_content", "")),
            problem_name=str(problem_info.get("problem_name", "")),
            domain_name=str(problem_info.get("domain_name", "")),
            env_name=_str_attr(attrs.get("env_name", "")),
            env_args=env_args,
            generation=generation,
            ours=ours,
        )

    def index(self) -> list[DemoIndexEntry]:
        """Every demo's key, length, init-state index and expert seed, without reading arrays."""
        with _as_demo_file_error(str(self.path)):
            return self._index()

    def _index(self) -> list[DemoIndexEntry]:
        entries = []
        for key in self.keys:
            group = self._group(key)
            try:
                num_samples = int(group.attrs["num_samples"]) if "num_samples" in group.attrs else len(group["actions"])
            except (KeyError, OSError) as exc:
                raise DemoFileError(f"{self.path}: {key} has neither attr 'num_samples' nor 'actions' ({exc})") from None
            entries.append(
                DemoIndexEntry(
                    key=key,
                    num_samples=num_samples,
                    init_state_index=_optional_index(group.attrs.get("init_state_index")),
                    expert_seed=_optional_index(group.attrs.get("expert_seed")),
                    dart_noise_std=_optional_float(group.attrs.get("dart_noise_std")),
                )
            )
        return entries

    def _group(self, key: str):
        try:
            return self._data[key]
        except (KeyError, OSError) as exc:
            raise DemoFileError(f"{self.path}: cannot open demo {key!r} ({exc})") from None

    def states(self, key: str) -> np.ndarray:
        """``(T, S)`` flattened MuJoCo states of one demo, without reading its images."""
        with _as_demo_file_error(f"{self.path}: {key}"):
            if key not in self.keys:
                raise DemoFileError(f"{self.path}: no demo {key!r}; the file has {len(self.keys)} demos")
            group = self._group(key)
            if "states" not in group:
                raise DemoFileError(f"{self.path}: {key}: missing key 'states'")
            return np.asarray(group["states"][()], dtype=np.float64)

    def read(self, key: str) -> Demo:
        """One demo by key (``demo_3``)."""
        with _as_demo_file_error(f"{self.path}: {key}"):
            return self._read(key)

    def _read(self, key: str) -> Demo:
        if key not in self.keys:
            raise DemoFileError(f"{self.path}: no demo {key!r}; the file has {len(self.keys)} demos")
        group = self._group(key)
        where = f"{self.path}: {key}"

        def dataset(name: str) -> np.ndarray:
            try:
                if name not in group:
                    raise DemoFileError(f"{where}: missing key {name!r}")
                return group[name][()]
            except DemoFileError:
                raise
            except (KeyError, OSError, RuntimeError, ValueError) as exc:
                raise DemoFileError(f"{where}: cannot read {name!r} (truncated or corrupt file?): {exc}") from None

        def optional(name: str) -> np.ndarray | None:
            return dataset(name) if name in group else None

        obs = {name: dataset(f"obs/{name}") for name in (*IMAGE_FIELDS, "joint_states", "gripper_states")}
        for name, columns in (("ee_pos", slice(0, 3)), ("ee_ori", slice(3, 6))):
            value = optional(f"obs/{name}")
            if value is None:
                if "obs/ee_states" not in group:
                    raise DemoFileError(f"{where}: missing key 'obs/{name}' (and no 'obs/ee_states' to derive it from)")
                ee_states = dataset("obs/ee_states")
                if ee_states.ndim != 2 or ee_states.shape[1] < 6:
                    raise DemoFileError(f"{where}: 'obs/ee_states' must be (T, 6) to derive {name}; got {ee_states.shape}")
                value = ee_states[:, columns]
            obs[name] = value
        attrs = group.attrs
        extra: dict[str, Any] = {"source_file": str(self.path)}
        try:
            return Demo(
                **obs,
                actions=dataset("actions"),
                states=dataset("states"),
                rewards=optional("rewards"),
                dones=optional("dones"),
                executed_actions=optional("executed_actions"),
                model_body_pos=optional("model_body_pos"),
                model_body_quat=optional("model_body_quat"),
                language=_str_attr(attrs.get("language", "")) or self.meta.language,
                suite=_str_attr(attrs.get("suite", "")) or self.meta.suite,
                task_name=_str_attr(attrs.get("task_name", "")) or self.meta.task_name,
                init_state_index=_optional_index(attrs.get("init_state_index")),
                expert_seed=_optional_index(attrs.get("expert_seed")),
                dart_noise_std=_optional_float(attrs.get("dart_noise_std")),
                key=key,
                extra=extra,
            )
        except ValidationError as exc:
            raise DemoFileError(f"{where}: invalid demo: {exc}") from None


def open_demo_file(path: str | os.PathLike) -> DemoFileReader:
    """Open a demo file for lazy reading (use as a context manager)."""
    return DemoFileReader(path)


def iter_demo_file(path: str | os.PathLike) -> Iterator[Demo]:
    """The demos of a file one at a time, in key order (``demo_0, demo_1, ..., demo_10``)."""
    with DemoFileReader(path) as reader:
        yield from reader


def read_demo_file(path: str | os.PathLike) -> list[Demo]:
    """All demos of a file (ours or an official LIBERO one), in key order."""
    return list(iter_demo_file(path))


def read_demo_file_meta(path: str | os.PathLike) -> DemoFileMeta:
    with DemoFileReader(path) as reader:
        return reader.meta


def read_demo_index(path: str | os.PathLike) -> list[DemoIndexEntry]:
    with DemoFileReader(path) as reader:
        return reader.index()


def _open_h5(path: Path):
    if not path.exists():
        raise DemoFileError(f"{path}: demo file does not exist")
    if not path.is_file():
        raise DemoFileError(f"{path}: not a file")
    if not h5py.is_hdf5(path):
        size = path.stat().st_size
        raise DemoFileError(f"{path}: not an HDF5 file ({size} bytes, no HDF5 signature; empty or corrupt)")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DemoFileError(f"{path}: cannot open HDF5 file (truncated or corrupt?): {exc}") from None


def _sorted_demo_keys(path: Path, data) -> list[str]:
    try:
        names = list(data.keys())
    except (OSError, RuntimeError, KeyError) as exc:
        raise DemoFileError(f"{path}: cannot list group 'data' (truncated or corrupt file?): {exc}") from None
    keys = [name for name in names if _DEMO_KEY.match(name)]
    if not keys:
        raise DemoFileError(f"{path}: group 'data' has no demo_<i> groups (found {names[:5]})")
    return sorted(keys, key=lambda k: int(_DEMO_KEY.match(k).group(1)))


def _str_attr(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _str_attr(value.item())
    return "" if value is None else str(value)


def _json_attr(path: Path, attrs, name: str) -> dict[str, Any]:
    if name not in attrs:
        raise DemoFileError(f"{path}: missing attribute data.attrs[{name!r}]")
    try:
        value = json.loads(_str_attr(attrs[name]))
    except (json.JSONDecodeError, OSError) as exc:
        raise DemoFileError(f"{path}: data.attrs[{name!r}] is not valid JSON: {exc}") from None
    if not isinstance(value, dict):
        raise DemoFileError(f"{path}: data.attrs[{name!r}] must be a JSON object")
    return value


def _optional_float(value: Any) -> float | None:
    """A float attribute that may be missing or stored as NaN (our writer's "none")."""
    return None if value is None or not np.isfinite(value) else float(value)


def _optional_index(value: Any) -> int | None:
    if value is None:
        return None
    value = int(np.asarray(value).item())
    return None if value < 0 else value


def _task_name_from_paths(path: Path, bddl_file_name: str) -> str:
    """LIBERO names files ``<task>_demo.hdf5`` after the BDDL file ``<task>.bddl``."""
    if bddl_file_name:
        return Path(bddl_file_name).stem
    stem = path.stem
    return stem[: -len("_demo")] if stem.endswith("_demo") else stem


def _suite_from_paths(task_name: str, bddl_file_name: str) -> str:
    """An official file's suite: the BDDL file's folder (``bddl_files/libero_object/x.bddl``), with
    the libero_90 tasks of this project's ``libero_different_scenes`` suite mapped to it."""
    folder = Path(bddl_file_name).parent.name if bddl_file_name else ""
    if task_name in DIFFERENT_SCENES_TASKS and folder in ("", "libero_90"):
        return DIFFERENT_SCENES
    return folder or "unknown"
