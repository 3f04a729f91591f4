"""Trajectory data: ground-truth and noisy (observed) demonstrations, with validation and I/O.

A trajectory is the sequence of pairs ``(s_0, a_0), ..., (s_{T-1}, a_{T-1})``.  A
:class:`NoisyTrajectory` is what the learner's perception reports: observed pairs and a
confidence score ``c(<s, a>) in (0, 1]`` per step (the paper's Fig. 2 and Eq. 7).

Files: JSON Lines (one object per trajectory, human readable) or ``.npz`` (compact,
ragged lengths kept through an offsets array).
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .mdp import DTYPE, MDPValidationError, TabularMDP

__all__ = [
    "DataValidationError",
    "atomic_write",
    "NoisyTrajectory",
    "ObservedBatch",
    "Trajectory",
    "load_trajectories",
    "observed_batch",
    "save_trajectories",
    "validate_trajectories",
]

FORMAT_VERSION = 1


class DataValidationError(MDPValidationError):
    """Invalid trajectory data, naming the field (with the trajectory), the step and the value.

    Messages read ``"trajectories[3], step 2: action not allowed in its state (got ...)"``.
    """

    def __init__(self, field: str, message: str | None = None, index=None, value=None):
        if message is None:  # rebuilt from its full message (pickle, pyro.poutine.trace)
            MDPValidationError.__init__(self, field)
            return
        ValueError.__init__(self)
        self.field, self.index, self.value = field, index, value
        text = field if index is None else f"{field}, step {index}"
        text += f": {message}"
        if value is not None:
            text += f" (got {value!r})"
        self.args = (text,)


def _numeric_tensor(x, field: str) -> torch.Tensor:
    if torch.is_tensor(x):
        return x
    try:
        arr = np.asarray(x)
        if arr.dtype == object or arr.dtype.kind in "USV":
            raise TypeError(f"non-numeric values of dtype {arr.dtype}")
        return torch.as_tensor(arr)
    except (TypeError, ValueError) as exc:
        raise DataValidationError(field, f"expected a numeric sequence: {exc}") from exc


def _long_vector(x, field: str) -> torch.Tensor:
    t = _numeric_tensor(x, field)
    if t.dim() != 1:
        raise DataValidationError(field, "expected a 1-D sequence", value=tuple(t.shape))
    if t.is_floating_point():
        if not torch.isfinite(t).all() or not torch.equal(t, t.round()):
            raise DataValidationError(field, "expected integer indices")
    elif t.dtype == torch.bool:
        raise DataValidationError(field, "expected integer indices, got booleans")
    return t.to(torch.long)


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


def validate_trajectories(mdp: TabularMDP, trajectories: Sequence[Trajectory],
                          field: str = "trajectories", allow_disallowed: bool = False) -> None:
    """Check index ranges and allowed actions of every trajectory against ``mdp``.

    Raises a :class:`DataValidationError` naming the trajectory and step.  Observed pairs
    of a NoisyTrajectory may be disallowed pairs only if ``allow_disallowed`` is set.
    """
    if isinstance(trajectories, Trajectory):
        raise DataValidationError(field, "expected a list of trajectories, got one trajectory")
    if len(trajectories) == 0:
        raise DataValidationError(field, "empty: a session needs at least one trajectory")
    S, A = mdp.num_states, mdp.num_actions
    for n, tr in enumerate(trajectories):
        if not isinstance(tr, Trajectory):
            raise DataValidationError(field, "expected a Trajectory", n, type(tr).__name__)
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
    if isinstance(trajectories, Trajectory):
        raise DataValidationError(field, "expected a list of trajectories, got one trajectory")
    trajectories = list(trajectories)
    if not trajectories:
        raise DataValidationError(field, "empty: need at least one trajectory")
    for n, tr in enumerate(trajectories):
        if not isinstance(tr, Trajectory):
            raise DataValidationError(f"{field}[{n}]", "expected a Trajectory",
                                      value=type(tr).__name__)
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


# ---------------------------------------------------------------------- I/O
def atomic_write(path: str | os.PathLike, write) -> None:
    """Write a file atomically: ``write(binary_file)`` into a temporary file beside ``path``,
    fsync, then rename over ``path``; on any error the temporary file is removed and
    ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_trajectories(path: str | os.PathLike, trajectories: Iterable[Trajectory]) -> None:
    """Save trajectories to ``.jsonl`` (JSON Lines) or ``.npz``, chosen by the suffix.

    Writes atomically (a temporary file renamed into place).
    """
    path = Path(path)
    trajs = list(trajectories)
    for n, t in enumerate(trajs):
        if not isinstance(t, Trajectory):
            raise DataValidationError("trajectories", "expected a Trajectory", n,
                                      type(t).__name__)
    noisy = [isinstance(t, NoisyTrajectory) for t in trajs]
    if trajs and any(noisy) != all(noisy):
        raise DataValidationError("trajectories", "cannot mix Trajectory and NoisyTrajectory")
    if path.suffix == ".jsonl":
        def write(fh):
            for t in trajs:
                fh.write((json.dumps(t.to_dict()) + "\n").encode())
        atomic_write(path, write)
    elif path.suffix == ".npz":
        lengths = np.array([len(t) for t in trajs], dtype=np.int64)
        arrays = {
            "format_version": np.array(FORMAT_VERSION),
            "lengths": lengths,
            "states": np.concatenate([t.states.numpy() for t in trajs]) if trajs
            else np.zeros(0, np.int64),
            "actions": np.concatenate([t.actions.numpy() for t in trajs]) if trajs
            else np.zeros(0, np.int64),
        }
        if trajs and all(noisy):
            arrays["confidence"] = np.concatenate([t.confidence.numpy() for t in trajs])
        atomic_write(path, lambda fh: np.savez(fh, **arrays))
    else:
        raise DataValidationError("path", "expected a .jsonl or .npz file", value=str(path))


def load_trajectories(path: str | os.PathLike) -> list[Trajectory]:
    """Load trajectories saved by :func:`save_trajectories`.

    Returns NoisyTrajectory objects when confidences are present.  Raises a
    :class:`DataValidationError` naming the file and line (or array) on malformed input.
    """
    path = Path(path)
    if not path.exists():
        raise DataValidationError("path", "file not found", value=str(path))
    out: list[Trajectory] = []
    if path.suffix == ".jsonl":
        with open(path, "rb") as fh:
            for lineno, raw in enumerate(fh, start=1):
                try:
                    line = raw.decode("utf-8")
                    if not line.strip():
                        continue
                    d = json.loads(line)
                    if not isinstance(d, dict) or "states" not in d or "actions" not in d:
                        raise ValueError("expected an object with 'states' and 'actions'")
                    if "confidence" in d:
                        out.append(NoisyTrajectory(d["states"], d["actions"], d["confidence"]))
                    else:
                        out.append(Trajectory(d["states"], d["actions"]))
                except (ValueError, TypeError) as exc:
                    raise DataValidationError(f"{path.name} line {lineno}",
                                              f"malformed trajectory: {exc}") from exc
    elif path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                version = int(z["format_version"])
                if version != FORMAT_VERSION:
                    raise ValueError(f"unsupported format_version {version}")
                lengths = z["lengths"]
                states, actions = z["states"], z["actions"]
                conf = z["confidence"] if "confidence" in z.files else None
        except (OSError, KeyError, ValueError, TypeError, EOFError,
                zipfile.BadZipFile) as exc:
            raise DataValidationError(path.name, f"malformed trajectory file: {exc}") from exc
        for name, arr in (("lengths", lengths), ("states", states), ("actions", actions),
                          ("confidence", conf)):
            if arr is not None and arr.ndim != 1:
                raise DataValidationError(f"{path.name} {name}", "expected a 1-D array",
                                          value=tuple(arr.shape))
        if lengths.dtype.kind not in "iu" or (lengths < 1).any():
            raise DataValidationError(f"{path.name} lengths", "expected positive integers",
                                      value=lengths.tolist()[:10])
        if lengths.sum() != len(states) or len(states) != len(actions) or (
                conf is not None and len(conf) != len(states)):
            raise DataValidationError(path.name, "array lengths do not match 'lengths'")
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        for i in range(len(lengths)):
            sl = slice(offsets[i], offsets[i + 1])
            try:
                if conf is not None:
                    out.append(NoisyTrajectory(states[sl], actions[sl], conf[sl]))
                else:
                    out.append(Trajectory(states[sl], actions[sl]))
            except DataValidationError as exc:
                raise DataValidationError(f"{path.name} trajectory {i}", str(exc)) from exc
    else:
        raise DataValidationError("path", "expected a .jsonl or .npz file", value=str(path))
    return out
