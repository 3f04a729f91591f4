"""Trajectory data: ground-truth and noisy (observed) demonstrations, with validation and I/O.

A trajectory is the sequence of pairs ``(s_0, a_0), ..., (s_{T-1}, a_{T-1})``.  A
:class:`NoisyTrajectory` is what the learner's perception reports: observed pairs and a
confidence score ``c(<s, a>) in (0, 1]`` per step (the paper's Fig. 2 and Eq. 7).

Files: JSON Lines (one object per trajectory, human readable, then a footer line with the
count and a SHA-256 checksum) or ``.npz`` (compact, ragged lengths kept through an offsets
array, with a count and a checksum), always written atomically (:func:`atomic_write`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import time
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from .errors import CorruptFileError, DataValidationError, MDPValidationError
from .seeding import as_generator
from .validate import (
    DTYPE,
    INDEX_LIMIT,
    check_mdp,
    check_policy_values,
    check_shape,
    dense,
    distribution,
    positive_int,
    prob_tol,
    real_array,
)

if TYPE_CHECKING:
    from .mdp import TabularMDP

__all__ = [
    "DataValidationError",
    "atomic_write",
    "NoisyTrajectory",
    "ObservedBatch",
    "Trajectory",
    "load_trajectories",
    "observed_batch",
    "read_npz",
    "rollout",
    "save_trajectories",
    "trajectory_list",
    "validate_trajectories",
]


def _numeric_tensor(x, field: str) -> torch.Tensor:
    """A dense CPU tensor of real numbers from a list, array or tensor (a copy)."""
    t = real_array(x.detach() if torch.is_tensor(x) else x, field, error=DataValidationError)
    return (t.to_dense() if t.is_sparse else t).clone()


def _long_vector(x, field: str) -> torch.Tensor:
    t = _numeric_tensor(x, field)
    if t.dim() != 1:
        raise DataValidationError(field, "expected a 1-D sequence", value=tuple(t.shape))
    if t.dtype == torch.bool:
        raise DataValidationError(field, "expected integer indices, got booleans")
    if t.is_floating_point():
        t64 = t.to(torch.float64)
        bad = ~torch.isfinite(t64) | (t64 != t64.round())
        if bad.any():
            i = int(bad.nonzero()[0, 0])
            raise DataValidationError(field, "expected integer indices", i, float(t64[i]))
        big = t64.abs() >= INDEX_LIMIT
    else:
        big = (t.abs() >= INDEX_LIMIT) if t.dtype == torch.int64 else torch.zeros_like(
            t, dtype=torch.bool)
    if big.any():
        i = int(big.nonzero()[0, 0])
        raise DataValidationError(field, "index out of the int64 range", i, t[i].item())
    return t.to(torch.long).contiguous()


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A ground-truth trajectory: ``states[t]``, ``actions[t]`` (LongTensors of length T)."""

    states: torch.Tensor
    actions: torch.Tensor

    def __post_init__(self):
        s = _long_vector(self.states, "states")
        a = _long_vector(self.actions, "actions")
        if s.shape != a.shape:
            raise DataValidationError("actions", "must have the same length as states",
                                      value=(len(s), len(a)))
        if len(s) == 0:
            raise DataValidationError("states", "a trajectory needs at least one step")
        object.__setattr__(self, "states", s)
        object.__setattr__(self, "actions", a)

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def __eq__(self, other) -> bool:
        return (type(self) is type(other) and torch.equal(self.states, other.states)
                and torch.equal(self.actions, other.actions))

    def pairs(self) -> list[tuple[int, int]]:
        return list(zip(self.states.tolist(), self.actions.tolist()))

    def to_dict(self) -> dict:
        return {"states": self.states.tolist(), "actions": self.actions.tolist()}


@dataclass(frozen=True, eq=False)
class NoisyTrajectory(Trajectory):
    """Observed pairs with optional perception confidence scores ``c`` in ``(0, 1]``.

    ``confidence`` is one score per step, or ``None`` when the perception gives none.  A
    missing score (``None`` for the whole trajectory, or NaN / ``None`` at a step) means
    "no score": the step is evidence only through the observation model; it adds nothing
    to O-hat (Eq. 7) and carries no confidence evidence.  Stored as a float64 tensor with
    NaN where a score is missing (so ``confidence=None`` is all-NaN); JSON files write a
    missing score as ``null``.
    """

    confidence: torch.Tensor | None = None

    def __post_init__(self):
        super().__post_init__()
        c = self.confidence
        if c is None:
            c = torch.full((len(self),), float("nan"), dtype=DTYPE)
        elif isinstance(c, (list, tuple)):  # JSON: null marks a missing score
            c = [float("nan") if v is None else v for v in c]
        c = _numeric_tensor(c, "confidence").to(DTYPE)
        if c.dim() != 1 or c.shape[0] != len(self):
            raise DataValidationError("confidence", f"expected {len(self)} scores",
                                      value=tuple(c.shape))
        bad = ~c.isnan() & (~torch.isfinite(c) | (c <= 0) | (c > 1))
        if bad.any():
            t = int(bad.nonzero()[0, 0])
            raise DataValidationError("confidence", "must be finite and in (0, 1], or NaN for "
                                      "no score", t, float(c[t]))
        object.__setattr__(self, "confidence", c)

    @property
    def scored(self) -> torch.Tensor:
        """``[T]`` bool: the steps that carry a confidence score."""
        return ~self.confidence.isnan()

    @property
    def has_confidence(self) -> bool:
        """Whether any step carries a confidence score."""
        return bool(self.scored.any())

    def __eq__(self, other) -> bool:
        return super().__eq__(other) and torch.equal(self.confidence.nan_to_num(-1.0),
                                                     other.confidence.nan_to_num(-1.0))

    def to_dict(self) -> dict:
        d = super().to_dict()
        d["confidence"] = [None if v != v else v for v in self.confidence.tolist()]
        return d


def trajectory_list(trajectories, field: str = "trajectories") -> list:
    """``trajectories`` (any iterable of Trajectory) as a list; a DataValidationError for a
    single trajectory, ``None``, a string, a mapping or a non-iterable.  Elements are not
    checked here."""
    if isinstance(trajectories, Trajectory):
        raise DataValidationError(field, "expected a list of trajectories, got one trajectory")
    if trajectories is None or isinstance(trajectories, (str, bytes, dict)):
        raise DataValidationError(field, "expected a list of trajectories",
                                  value=type(trajectories).__name__)
    if isinstance(trajectories, list):
        return trajectories
    try:
        return list(trajectories)
    except TypeError as exc:
        raise DataValidationError(field, "expected a list of trajectories",
                                  value=type(trajectories).__name__) from exc


def _trajectories(trajectories, field: str, empty: str | None = None) -> list[Trajectory]:
    """:func:`trajectory_list`, every element a Trajectory; an empty list is refused
    when ``empty`` is given (``"empty: {empty} at least one trajectory"``)."""
    trajectories = trajectory_list(trajectories, field)
    if empty is not None and not trajectories:
        raise DataValidationError(field, f"empty: {empty} at least one trajectory")
    for n, tr in enumerate(trajectories):
        if not isinstance(tr, Trajectory):
            raise DataValidationError(f"{field}[{n}]", "expected a Trajectory",
                                      value=type(tr).__name__)
    return trajectories


def validate_trajectories(mdp: TabularMDP, trajectories: Sequence[Trajectory],
                          field: str = "trajectories", allow_disallowed: bool = False) -> None:
    """Check index ranges and allowed actions of every trajectory against ``mdp``.

    Raises a :class:`DataValidationError` naming the trajectory and step.  Observed pairs
    of a NoisyTrajectory may be disallowed pairs only if ``allow_disallowed`` is set.
    """
    check_mdp(mdp)
    trajectories = _trajectories(trajectories, field, "a session needs")
    S, A = mdp.num_states, mdp.num_actions
    for n, tr in enumerate(trajectories):
        s, a = tr.states, tr.actions
        bad = (s < 0) | (s >= S)
        if bad.any():
            t = int(bad.nonzero()[0, 0])
            raise DataValidationError(f"{field}[{n}].states", f"state index out of range "
                                      f"[0, {S})", t, int(s[t]))
        bad = (a < 0) | (a >= A)
        if bad.any():
            t = int(bad.nonzero()[0, 0])
            raise DataValidationError(f"{field}[{n}].actions", f"action index out of range "
                                      f"[0, {A})", t, int(a[t]))
        if not allow_disallowed:
            bad = ~mdp.allowed[s, a]
            if bad.any():
                t = int(bad.nonzero()[0, 0])
                raise DataValidationError(
                    f"{field}[{n}]", "action not allowed in its state", t,
                    (mdp.state_names[int(s[t])], mdp.action_names[int(a[t])]))


@dataclass(frozen=True, eq=False)
class ObservedBatch:
    """Observed trajectories as padded valid-pair indices: what inference consumes.

    Attributes:
        pairs: ``[N, T]`` observed pair index into ``mdp.valid_pairs`` (0 where padded).
        mask: ``[N, T]`` bool, True on real steps.
        lengths: ``[N]``.
        confidence: ``[N, T]`` confidence scores; NaN where padded or where a step has no
            score (a plain :class:`Trajectory`, or a missing score): such a step is
            evidence only through the observation model.
        offset: index of the first trajectory in the batch this one was selected from
            (errors name trajectories by their index there).
    """

    pairs: torch.Tensor
    mask: torch.Tensor
    lengths: torch.Tensor
    confidence: torch.Tensor
    offset: int = 0

    @property
    def num_trajectories(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def max_length(self) -> int:
        return int(self.pairs.shape[1])

    @property
    def has_confidence(self) -> torch.Tensor:
        """``[N, T]`` bool: real steps with a confidence score."""
        return self.mask & ~torch.isnan(self.confidence)

    def select(self, rows: slice) -> ObservedBatch:
        """The trajectories ``rows`` (a slice; same padded length)."""
        return ObservedBatch(self.pairs[rows], self.mask[rows], self.lengths[rows],
                             self.confidence[rows], self.offset + (rows.start or 0))

    def chunks(self, max_elements: int, width: int):
        """Slices of trajectories, each with at most ``max_elements`` ``T x width`` cells
        (at least one trajectory per chunk): bounded memory for per-pair recursions."""
        step = max(1, int(max_elements) // max(1, self.max_length * int(width)))
        for start in range(0, self.num_trajectories, step):
            yield slice(start, min(start + step, self.num_trajectories))


def observed_batch(mdp: TabularMDP, trajectories: Sequence[Trajectory],
                   field: str = "trajectories") -> ObservedBatch:
    """Validate observed trajectories and map their pairs to valid-pair indices.

    Vectorized over all steps.  Raises a :class:`DataValidationError` naming the
    trajectory and step for an index out of range or a pair that is not a valid pair of
    the MDP, and for trajectories longer than a finite horizon.
    """
    check_mdp(mdp)
    trajectories = _trajectories(trajectories, field, "need")
    lengths = torch.tensor([len(t) for t in trajectories], dtype=torch.long)
    N, T = len(trajectories), int(lengths.max())
    states = torch.cat([t.states for t in trajectories])
    actions = torch.cat([t.actions for t in trajectories])
    conf = torch.cat([t.confidence if getattr(t, "confidence", None) is not None
                      else torch.full((len(t),), float("nan"), dtype=DTYPE)
                      for t in trajectories]).to(DTYPE)
    offsets = torch.cumsum(lengths, 0) - lengths

    def where(flat_bad):
        i = int(flat_bad.nonzero()[0, 0])
        n = int(torch.searchsorted(offsets, torch.tensor(i), right=True)) - 1
        return n, i - int(offsets[n]), i

    S, A = mdp.num_states, mdp.num_actions
    for name, x, size in (("states", states, S), ("actions", actions, A)):
        bad = (x < 0) | (x >= size)
        if bad.any():
            n, t, i = where(bad)
            raise DataValidationError(f"{field}[{n}].{name}", f"{name[:-1]} index out of "
                                      f"range [0, {size})", t, int(x[i]))
    idx = mdp.pair_index[states, actions]
    if (idx < 0).any():
        n, t, i = where(idx < 0)
        raise DataValidationError(
            f"{field}[{n}]", "observed pair is not a valid state-action pair of the MDP", t,
            (mdp.state_names[int(states[i])], mdp.action_names[int(actions[i])]))
    if mdp.horizon is not None and T > mdp.horizon:
        n = int(lengths.argmax())
        raise DataValidationError(f"{field}[{n}]", f"longer than the horizon {mdp.horizon}",
                                  value=T)
    mask = torch.arange(T)[None, :] < lengths[:, None]
    pairs = torch.zeros(N, T, dtype=torch.long).masked_scatter_(mask, idx)
    confidence = torch.full((N, T), float("nan"), dtype=DTYPE).masked_scatter_(mask, conf)
    return ObservedBatch(pairs, mask, lengths, confidence)


# ---------------------------------------------------------------------- rollouts
#: The most steps ``rollout`` draws in one call (``num_trajectories * length``).
MAX_ROLLOUT_STEPS = 2**28


def rollout(mdp: TabularMDP, policy: torch.Tensor, num_trajectories: int, length: int,
            seed=None, initial=None) -> list[Trajectory]:
    """Sample ``num_trajectories`` ground-truth trajectories of ``length`` pairs.

    ``policy`` is ``[S, A]`` (stationary) or ``[H, S, A]`` (time-indexed, ``H >= length``),
    checked by :func:`~rimeo_ppl.validate.check_policy_values`; ``initial`` (default
    ``mdp.initial``) a distribution ``[S]``.  ``seed``: ``int | torch.Generator | None``
    (see :mod:`rimeo_ppl.seeding`; a generator is advanced).  Vectorized over
    trajectories; deterministic for a seed.  Also ``mdp.rollout(policy, ...)``.
    """
    check_mdp(mdp)
    N = positive_int(num_trajectories, "num_trajectories")
    length = positive_int(length, "length")
    if N * length > MAX_ROLLOUT_STEPS:
        raise MDPValidationError("num_trajectories", f"num_trajectories * length must be at "
                                 f"most {MAX_ROLLOUT_STEPS:,}", value=(N, length))
    generator = as_generator(seed)
    pol = _rollout_policy(mdp, policy, length)
    p0 = mdp.initial if initial is None else distribution(initial, "initial", mdp.num_states)
    S, A = mdp.num_states, mdp.num_actions
    T = mdp.dense_transitions() if not mdp.is_sparse else None
    if T is None:
        # Sparse MDP: sample the next state from the selected CSR rows only, padded to the
        # largest row (never an [N, S] or [N, S, A] dense array).
        crow = mdp._T_csr.crow_indices()
        col = mdp._T_csr.col_indices()
        val = mdp._T_csr.values()
        width = max(int((crow[1:] - crow[:-1]).max()), 1)
        offs = torch.arange(width)
    states = torch.empty(N, length, dtype=torch.long)
    actions = torch.empty(N, length, dtype=torch.long)
    s = torch.multinomial(p0.expand(N, S), 1, generator=generator).squeeze(1)
    for t in range(length):
        pi_t = pol if pol.dim() == 2 else pol[t]
        a = torch.multinomial(pi_t[s], 1, generator=generator).squeeze(1)
        states[:, t], actions[:, t] = s, a
        if t + 1 < length:
            if T is not None:
                s = torch.multinomial(T[s, a], 1, generator=generator).squeeze(1)
            else:
                rows = s * A + a
                start, stop = crow[rows], crow[rows + 1]
                pos = start[:, None] + offs  # [N, width]
                inside = pos < stop[:, None]
                pos = torch.where(inside, pos, 0)
                probs = torch.where(inside, val[pos], 0.0)
                k = torch.multinomial(probs, 1, generator=generator).squeeze(1)
                s = col[pos[torch.arange(N), k]]
    return [Trajectory(states[i], actions[i]) for i in range(N)]


def _rollout_policy(mdp: TabularMDP, policy, length: int) -> torch.Tensor:
    """The checked policy of :func:`rollout`: ``[S, A]`` or its first ``length`` steps."""
    tol = prob_tol(policy)
    pol = dense(policy, "policy", mdp.dtype)
    S, A = mdp.num_states, mdp.num_actions
    if pol.dim() == 2:
        check_shape(pol, "policy", (S, A))
    elif pol.dim() == 3:
        if pol.shape[1:] != (S, A) or pol.shape[0] < length:
            raise MDPValidationError("policy", f"expected [H>={length}, {S}, {A}]",
                                     value=tuple(pol.shape))
        pol = pol[:length]
    else:
        raise MDPValidationError("policy", "expected [S, A] or [H, S, A]",
                                 value=tuple(pol.shape))
    check_policy_values(mdp, pol, "policy", tol)
    return pol


# ---------------------------------------------------------------------- files
def _as_path(path, field: str = "path") -> Path:
    if isinstance(path, (bytes, bytearray)):
        path = os.fsdecode(path)
    if not isinstance(path, (str, os.PathLike)):
        raise DataValidationError(field, "expected a file path (str or os.PathLike)",
                                  value=type(path).__name__)
    p = Path(path)
    if str(p) in ("", "."):
        raise DataValidationError(field, "expected a file path", value=str(path))
    return p


def _umask() -> int:
    """The process umask, read without changing it where possible (Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # pragma: no cover - other systems
    os.umask(mask)  # pragma: no cover
    return mask  # pragma: no cover


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (POSIX); a no-op where unsupported."""
    if not hasattr(os, "O_DIRECTORY"):  # pragma: no cover - Windows
        return
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:  # pragma: no cover
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems without directory fsync
        pass
    finally:
        os.close(fd)


#: A temporary file of a save whose writer is gone is removed by the next save of the same
#: target; one of an unknown writer (another naming scheme) once it is this old (seconds).
STALE_TEMPORARY_SECONDS = 3600.0


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _remove_stale_temporaries(path: Path) -> None:
    """Remove ``.<name>.<pid>.<random>.tmp`` files left beside ``path`` by saves that were
    killed (their process is gone), and older ones of unknown origin."""
    prefix, suffix = f".{path.name}.", ".tmp"
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return
    now = time.time()
    for entry in entries:
        name = entry.name
        if not (name.startswith(prefix) and name.endswith(suffix)) or len(name) <= len(
                prefix) + len(suffix):
            continue
        middle = name[len(prefix):-len(suffix)]
        pid_text, _, rest = middle.partition(".")
        try:
            if pid_text.isdigit() and rest:
                pid = int(pid_text)
                stale = pid != os.getpid() and not _pid_alive(pid)
            else:
                stale = now - entry.stat(follow_symlinks=False).st_mtime > \
                    STALE_TEMPORARY_SECONDS
            if stale and entry.is_file(follow_symlinks=False):
                os.unlink(entry.path)
        except OSError:
            continue  # raced with another cleaner or writer


def atomic_write(path: str | os.PathLike, write) -> None:
    """Write a file atomically: ``write(binary_file)`` into a temporary file beside ``path``
    (``.<name>.<pid>.<random>.tmp``), fsync, rename over ``path``, fsync the directory.

    On any error the temporary file is removed and ``path`` is untouched; after a crash
    (even SIGKILL) ``path`` holds the old or the new content, never a mix, and the next
    save of the same target removes temporaries whose process is gone.  The file gets the
    permissions of a new file under the process umask (0644 under umask 022), also when it
    replaces an existing file.
    """
    path = _as_path(path)
    if not callable(write):
        raise MDPValidationError("write", "expected a function of a binary file",
                                 value=type(write).__name__)
    if path.is_dir():
        raise DataValidationError("path", "is a directory", value=str(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temporaries(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.",
                                   suffix=".tmp")
    except OSError as exc:  # a parent that is a file, no permission, ...
        raise DataValidationError("path", f"cannot write there ({type(exc).__name__}: "
                                  f"{exc.strerror or exc})", value=str(path)) from exc
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


# ---------------------------------------------------------------------- safe npz reading
#: The largest member :func:`read_npz` decompresses (bytes).
MAX_NPZ_MEMBER_BYTES = 2**31


def read_npz(path: str | os.PathLike, names: Iterable[str] | None = None,
             *, max_member_bytes: int = MAX_NPZ_MEMBER_BYTES) -> dict[str, np.ndarray]:
    """Read arrays of an ``.npz`` without pickle, trusting nothing in the file.

    Every member read is CRC-checked by ``zipfile``; its ``.npy`` header is parsed and its
    size checked against the data before any array is made (a flipped shape cannot ask
    for terabytes); object dtypes, duplicate or non-``.npy`` members, unknown compression
    and oversized members are refused.  ``names``: only these members are read (others
    are ignored), absent ones are simply missing from the result.  Raises
    :class:`~rimeo_ppl.errors.CorruptFileError` for a bad file and ``OSError`` when it
    cannot be opened.
    """
    try:
        zf = zipfile.ZipFile(path)
    except OSError:  # not found, no permission, a directory: the caller reports it
        raise
    except Exception as exc:
        raise CorruptFileError(f"not a valid .npz archive ({type(exc).__name__}: {exc})") \
            from exc
    out: dict[str, np.ndarray] = {}
    try:
        with zf:
            infos = zf.infolist()
            seen: set[str] = set()
            for info in infos:
                if not info.filename.endswith(".npy") or info.is_dir():
                    raise CorruptFileError(f"unexpected member {info.filename!r}")
                key = info.filename[:-4]
                if key in seen:
                    raise CorruptFileError(f"duplicate member {info.filename!r}")
                seen.add(key)
            wanted = None if names is None else set(names)
            for info in infos:
                key = info.filename[:-4]
                if wanted is not None and key not in wanted:
                    continue
                if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise CorruptFileError(f"member {key!r}: unsupported compression "
                                           f"{info.compress_type}")
                if info.file_size > max_member_bytes:
                    raise CorruptFileError(f"member {key!r}: {info.file_size} bytes is more "
                                           f"than the limit {max_member_bytes}")
                data = zf.read(info)
                if len(data) != info.file_size:
                    raise CorruptFileError(f"member {key!r}: size mismatch")
                out[key] = _parse_npy(data, key)
    except CorruptFileError:
        raise
    except Exception as exc:
        raise CorruptFileError(f"corrupt .npz archive ({type(exc).__name__}: {exc})") \
            from exc
    return out


def _parse_npy(data: bytes, key: str) -> np.ndarray:
    import numpy.lib.format as npf

    fp = io.BytesIO(data)
    try:
        version = npf.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = npf.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npf.read_array_header_2_0(fp)
        else:
            raise CorruptFileError(f"member {key!r}: unsupported .npy version {version}")
    except CorruptFileError:
        raise
    except Exception as exc:
        raise CorruptFileError(f"member {key!r}: bad .npy header ({exc})") from exc
    if dtype.hasobject:
        raise CorruptFileError(f"member {key!r}: object arrays are not allowed")
    count = 1
    for n in shape:
        count *= int(n)
    offset = fp.tell()
    if count * dtype.itemsize != len(data) - offset:
        raise CorruptFileError(f"member {key!r}: header says {tuple(shape)} {dtype}, "
                               f"data has {len(data) - offset} bytes")
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    arr = arr.reshape(shape[::-1]).transpose() if fortran else arr.reshape(shape)
    return np.array(arr)  # an owned, writable copy


def _digest(items: Iterable[tuple[str, np.ndarray]]) -> str:
    """SHA-256 over names, dtypes, shapes and bytes of arrays (a content checksum)."""
    h = hashlib.sha256()
    for name, arr in items:
        a = np.ascontiguousarray(arr)
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------- trajectories
#: Version of the trajectory files: 2 adds the JSONL footer and the npz checksum.
FORMAT_VERSION = 2
#: The key of the last line of a JSON Lines file written by :func:`save_trajectories`.
JSONL_FOOTER_KEY = "rimeo_ppl_trajectories"
_JSONL_KEYS = {"states", "actions", "confidence"}


def _kind(trajs: Sequence[Trajectory]) -> str:
    if not trajs:
        return "empty"
    noisy = [isinstance(t, NoisyTrajectory) for t in trajs]
    if any(noisy) != all(noisy):
        raise DataValidationError("trajectories", "cannot mix Trajectory and NoisyTrajectory")
    return "noisy" if noisy[0] else "plain"


def save_trajectories(path: str | os.PathLike, trajectories: Iterable[Trajectory]) -> None:
    """Save trajectories to ``.jsonl`` (JSON Lines) or ``.npz``, chosen by the suffix.

    JSON Lines: one object per trajectory, then a footer line
    ``{"rimeo_ppl_trajectories": {"format_version": 2, "count": N, "kind": ...,
    "sha256": ...}}`` (the SHA-256 of the preceding bytes), so that truncation (also at a
    line boundary) and corruption are detected on loading.  ``.npz``: flat arrays with the
    lengths, a count and a checksum.  Writes atomically (:func:`atomic_write`).
    """
    path = _as_path(path)
    trajs = _trajectories(trajectories, "trajectories")
    kind = _kind(trajs)
    suffix = path.suffix.lower()
    if suffix == ".jsonl":
        body = b"".join((json.dumps(t.to_dict()) + "\n").encode() for t in trajs)
        footer = {JSONL_FOOTER_KEY: {"format_version": FORMAT_VERSION, "count": len(trajs),
                                     "kind": kind,
                                     "sha256": hashlib.sha256(body).hexdigest()}}
        data = body + (json.dumps(footer) + "\n").encode()
        atomic_write(path, lambda fh: fh.write(data))
    elif suffix == ".npz":
        arrays = {
            "lengths": np.array([len(t) for t in trajs], dtype=np.int64),
            "states": np.concatenate([t.states.numpy() for t in trajs]) if trajs
            else np.zeros(0, np.int64),
            "actions": np.concatenate([t.actions.numpy() for t in trajs]) if trajs
            else np.zeros(0, np.int64),
        }
        if kind == "noisy":
            arrays["confidence"] = np.concatenate([t.confidence.numpy() for t in trajs])
        checksum = _digest(sorted(arrays.items()))
        arrays.update(format_version=np.array(FORMAT_VERSION), count=np.array(len(trajs)),
                      sha256=np.frombuffer(checksum.encode(), dtype=np.uint8))
        atomic_write(path, lambda fh: np.savez(fh, **arrays))
    else:
        raise DataValidationError("path", "expected a .jsonl or .npz file", value=str(path))


def load_trajectories(path: str | os.PathLike, *, strict: bool = True) -> list[Trajectory]:
    """Load trajectories saved by :func:`save_trajectories`.

    Returns NoisyTrajectory objects when confidences are present.  Every problem raises
    a :class:`DataValidationError` naming the file and line (or array): a truncated,
    corrupt or foreign file, a checksum or count mismatch, a file mixing noisy and plain
    trajectories, unknown keys, bad values.  ``strict=False`` also reads JSON Lines
    without a footer (older files, files written by other tools); truncation at a line
    boundary is then undetectable.
    """
    path = _as_path(path)
    if not path.exists():
        raise DataValidationError("path", "file not found", value=str(path))
    if not path.is_file():
        raise DataValidationError("path", "not a regular file", value=str(path))
    suffix = path.suffix.lower()
    if suffix == ".jsonl":
        return _load_jsonl(path, strict)
    if suffix == ".npz":
        return _load_npz(path)
    raise DataValidationError("path", "expected a .jsonl or .npz file", value=str(path))


def _load_jsonl(path: Path, strict: bool) -> list[Trajectory]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataValidationError("path", f"cannot read ({exc})", value=str(path)) from exc
    lines = raw.splitlines(keepends=True)
    footer, body_end = None, len(raw)
    for i in range(len(lines) - 1, -1, -1):
        if lines[i].strip():
            try:
                obj = _json_line(path, i + 1, lines[i])
            except DataValidationError:
                obj = None  # reported below: no footer (strict) or a malformed line
            if isinstance(obj, dict) and set(obj) == {JSONL_FOOTER_KEY}:
                footer = obj[JSONL_FOOTER_KEY]
                body_end = sum(len(x) for x in lines[:i])
                lines = lines[:i]
            break
    if footer is None and strict:
        raise DataValidationError(path.name, "no footer line: the file is truncated or was "
                                  "not written by save_trajectories (load_trajectories(..., "
                                  "strict=False) reads plain JSON Lines)")
    out: list[Trajectory] = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        d = _json_line(path, lineno, line)
        field = f"{path.name} line {lineno}"
        if isinstance(d, dict) and JSONL_FOOTER_KEY in d:
            raise DataValidationError(field, "a footer before the end of the file (files "
                                      "concatenated?)")
        if not isinstance(d, dict) or "states" not in d or "actions" not in d:
            raise DataValidationError(field, "malformed trajectory: expected an object "
                                      "with 'states' and 'actions'")
        unknown = sorted(set(d) - _JSONL_KEYS)
        if unknown:
            raise DataValidationError(field, f"malformed trajectory: unknown keys {unknown}")
        try:
            if "confidence" in d:
                out.append(NoisyTrajectory(d["states"], d["actions"], d["confidence"]))
            else:
                out.append(Trajectory(d["states"], d["actions"]))
        except DataValidationError as exc:
            raise DataValidationError(field, f"malformed trajectory: {exc}") from exc
    try:
        kind = _kind(out)
    except DataValidationError as exc:
        raise DataValidationError(path.name, "mixes Trajectory and NoisyTrajectory lines "
                                  "(save_trajectories refuses to write such a file)") from exc
    if footer is not None:
        _check_jsonl_footer(path, footer, raw[:body_end], len(out), kind)
    return out


def _json_line(path: Path, lineno: int, line: bytes):
    try:
        return json.loads(line.decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        msg = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        raise DataValidationError(f"{path.name} line {lineno}",
                                  f"malformed trajectory: {msg}") from None


def _check_jsonl_footer(path: Path, footer, body: bytes, count: int, kind: str) -> None:
    field = f"{path.name} footer"
    if not isinstance(footer, dict):
        raise DataValidationError(field, "malformed footer")
    version = footer.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        raise DataValidationError(field, f"unsupported format_version (this version reads "
                                  f"{FORMAT_VERSION})", value=version)
    if footer.get("sha256") != hashlib.sha256(body).hexdigest():
        raise DataValidationError(field, "checksum mismatch: the file is corrupt or was "
                                  "edited")
    if type(footer.get("count")) is not int or footer["count"] != count:
        raise DataValidationError(field, f"holds {count} trajectories, the footer says "
                                  f"{footer.get('count')!r}")
    if footer.get("kind") != kind:
        raise DataValidationError(field, f"holds {kind} trajectories, the footer says "
                                  f"{footer.get('kind')!r}")


def _load_npz(path: Path) -> list[Trajectory]:
    names = ("format_version", "count", "sha256", "lengths", "states", "actions",
             "confidence")
    try:
        z = read_npz(path, names)
    except CorruptFileError as exc:
        raise DataValidationError(path.name, f"malformed trajectory file: {exc}") from None
    except OSError as exc:
        raise DataValidationError("path", f"cannot read ({exc})", value=str(path)) from exc
    for key in ("format_version", "lengths", "states", "actions"):
        if key not in z:
            raise DataValidationError(path.name, f"malformed trajectory file: no {key!r} "
                                      "array")
    v = z["format_version"]
    if v.shape != () or v.dtype.kind not in "iu":
        raise DataValidationError(path.name, "malformed trajectory file: format_version "
                                  "must be an integer scalar", value=v.tolist())
    version = int(v)
    if version not in (1, FORMAT_VERSION):
        raise DataValidationError(path.name, f"unsupported format_version {version} (this "
                                  f"version reads 1 and {FORMAT_VERSION})")
    lengths, states, actions = z["lengths"], z["states"], z["actions"]
    conf = z.get("confidence")
    if version >= 2:
        for key in ("count", "sha256"):
            if key not in z:
                raise DataValidationError(path.name, f"malformed trajectory file: no {key!r}"
                                          " array")
        payload = {k: z[k] for k in ("lengths", "states", "actions", "confidence") if k in z}
        try:
            stored = bytes(z["sha256"].astype(np.uint8, casting="equiv")).decode("ascii")
        except (TypeError, ValueError, UnicodeDecodeError):
            stored = None
        if z["sha256"].dtype != np.uint8 or stored != _digest(sorted(payload.items())):
            raise DataValidationError(path.name, "checksum mismatch: the file is corrupt or "
                                      "was edited")
        c = z["count"]
        if c.shape != () or c.dtype.kind not in "iu" or int(c) != len(lengths):
            raise DataValidationError(path.name, "count does not match 'lengths'",
                                      value=c.tolist())
    for name, arr in (("lengths", lengths), ("states", states), ("actions", actions),
                      ("confidence", conf)):
        if arr is not None and arr.ndim != 1:
            raise DataValidationError(f"{path.name} {name}", "expected a 1-D array",
                                      value=tuple(arr.shape))
    if lengths.dtype.kind not in "iu" or (lengths < 1).any():
        raise DataValidationError(f"{path.name} lengths", "expected positive integers",
                                  value=lengths.tolist()[:10])
    if int(lengths.sum()) != len(states) or len(states) != len(actions) or (
            conf is not None and len(conf) != len(states)):
        raise DataValidationError(path.name, "array lengths do not match 'lengths'")
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    out: list[Trajectory] = []
    for i in range(len(lengths)):
        sl = slice(int(offsets[i]), int(offsets[i + 1]))
        try:
            if conf is not None:
                out.append(NoisyTrajectory(states[sl], actions[sl], conf[sl]))
            else:
                out.append(Trajectory(states[sl], actions[sl]))
        except DataValidationError as exc:
            raise DataValidationError(f"{path.name} trajectory {i}", str(exc)) from exc
    return out
