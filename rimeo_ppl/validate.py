"""Input checks at the public boundary, each written once (one tolerance per concept).

Every failure raises a typed :class:`~rimeo_ppl.errors.MDPValidationError` (or the
subclass a caller passes as ``error``) naming the field, the index and the value.  Public
functions check their inputs once with these; internal calls trust them (docs/DESIGN.md,
"One validation layer").
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
import torch

from .errors import _UNSET, MDPValidationError

DTYPE = torch.float64
#: Tolerance on the sums of probability vectors and of the rows of stochastic matrices
#: (transitions, initial distributions, policies, confusion matrices):
#: ``|sum - 1| <= PROB_TOL``, and such rows are renormalized.  1e-6 accepts probabilities
#: computed or stored in single precision (or printed with 7 digits) in every dtype
#: alike; inputs of half precision get ``4 * eps`` of their dtype (:func:`prob_tol`).
PROB_TOL = 1e-6
#: Rows whose sum is within this of 1 are kept bit for bit (not renormalized), so that
#: exactly normalized inputs keep their fingerprint.
RENORMALIZE_ABOVE = 1e-12
#: The largest finite horizon: planning materializes ``[H, S, A]`` tensors, so both ``H``
#: and ``H * S * A`` are capped (MAX_POLICY_ELEMENTS float64 values are 2 GiB).
MAX_HORIZON = 1_000_000
MAX_POLICY_ELEMENTS = 2**28
#: Integers (indices) must fit an int64 comfortably (a float of 1e19 is not an index).
INDEX_LIMIT = 2**62

__all__ = [
    "DTYPE", "INDEX_LIMIT", "MAX_HORIZON", "MAX_POLICY_ELEMENTS", "PROB_TOL", "MDPBase",
    "as_tensor", "bool_mask", "check_finite", "check_horizon", "check_mdp",
    "check_policy_values", "check_seed", "check_shape", "dense", "distribution",
    "mdp_type_error", "positive_int", "positive_number", "prob_tol", "probabilities",
    "real_array", "real_scalar", "stochastic_rows",
]


class MDPBase:
    """Base class of :class:`rimeo_ppl.mdp.TabularMDP`, here so that the modules below
    ``mdp.py`` (trajectory data, rollouts) check for an MDP without importing it."""


def check_mdp(x: Any, field: str = "mdp"):
    """``x`` itself if it is a TabularMDP, else :func:`mdp_type_error`."""
    if not isinstance(x, MDPBase):
        raise mdp_type_error(x, field)
    return x


def _first(mask: torch.Tensor) -> tuple[int, ...]:
    """The index of the first True entry of ``mask``."""
    return tuple(int(i) for i in mask.nonzero()[0])


def mdp_type_error(x: Any, field: str = "mdp") -> MDPValidationError:
    """The error for an ``mdp`` that is not a TabularMDP, with a hint for what a user
    passes by mistake: a problem or a domain module (``.mdp()``), or the method itself."""
    what = x.__name__ if inspect.ismodule(x) else type(x).__name__
    hint = ""
    if callable(getattr(x, "mdp", None)):
        hint = f"; a {'module' if inspect.ismodule(x) else type(x).__name__}'s MDP is its .mdp()"
    elif inspect.ismethod(x) and x.__name__ == "mdp":
        hint = "; call the method: .mdp()"
    return MDPValidationError(field, "expected a TabularMDP" + hint, value=what)


# ---------------------------------------------------------------------- arrays
def real_array(x: Any, field: str, *, error: type[MDPValidationError] = MDPValidationError,
               expected: str = "") -> torch.Tensor:
    """``x`` (list, numpy array or tensor) as a CPU tensor of its own real dtype (bool,
    int or float; autograd kept); sparse tensors become coalesced COO.

    Refuses ragged, non-numeric (strings, ``None``, objects), complex and hybrid-sparse
    input and scipy sparse matrices; integers beyond int64 are refused, uint64 becomes
    int64 below :data:`INDEX_LIMIT` and float64 otherwise.  ``expected`` is appended to
    the messages (what the field should hold).
    """
    def fail(message: str, value: Any = _UNSET, *, cause=None):
        text = f"{message}; expected {expected}" if expected else message
        raise error(field, text, value=value) from cause

    if torch.is_tensor(x):
        if x.is_complex():
            fail("complex values are not supported", str(x.dtype))
        if x.layout != torch.strided:
            return _sparse_coo(x, field)
        return x.cpu() if x.device.type != "cpu" else x
    if (type(x).__module__ or "").startswith("scipy.sparse"):
        fail("scipy sparse matrices are not supported: pass a dense array or a torch "
             "sparse COO tensor", type(x).__name__)
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged nested lists, objects numpy cannot convert
        fail(f"ragged or non-numeric array ({exc})", cause=exc)
    if arr.dtype == object and arr.size and all(
            isinstance(v, int) and not isinstance(v, bool) for v in arr.flat):
        fail("integer out of the int64 range", next(v for v in arr.flat
                                                    if abs(v) >= INDEX_LIMIT))
    if arr.dtype.kind not in "biuf":
        fail("ragged or non-numeric array", str(arr.dtype))
    if arr.dtype.byteorder not in "=|":
        arr = arr.astype(arr.dtype.newbyteorder("="))
    if arr.dtype.kind == "u" and arr.dtype.itemsize == 8:  # torch converts no uint64
        small = not arr.size or int(arr.max()) < INDEX_LIMIT
        arr = arr.astype(np.int64 if small else np.float64)
    return torch.as_tensor(arr)


def _sparse_coo(x: torch.Tensor, field: str) -> torch.Tensor:
    """A coalesced CPU COO version of a sparse tensor of any layout (every dim sparse)."""
    if x.layout != torch.sparse_coo:
        try:
            x = x.to_sparse_coo()
        except Exception as exc:
            raise MDPValidationError(field, f"cannot convert this sparse layout to COO "
                                     f"({exc})", value=str(x.layout)) from exc
    if x.sparse_dim() != x.dim():
        raise MDPValidationError(field, "hybrid sparse tensors (dense value dimensions) "
                                 "are not supported: every dimension must be sparse "
                                 "(e.g. t.to_dense().to_sparse())",
                                 value=(x.sparse_dim(), x.dim()))
    return (x.cpu() if x.device.type != "cpu" else x).coalesce()


def as_tensor(x: Any, field: str, dtype: torch.dtype = DTYPE) -> torch.Tensor:
    """:func:`real_array` converted to ``dtype`` (no copy if possible; sparse kept)."""
    t = real_array(x, field)
    return t if t.dtype == dtype else t.to(dtype)


def dense(x: Any, field: str, dtype: torch.dtype = DTYPE) -> torch.Tensor:
    """:func:`as_tensor` made dense, detached and owned (a copy of the caller's data)."""
    t = as_tensor(x, field, dtype)
    return (t.to_dense() if t.is_sparse else t).detach().clone().contiguous()


def input_eps(x: Any) -> float:
    """Machine epsilon of the floating-point dtype of ``x`` (that of float64 otherwise)."""
    if torch.is_tensor(x):
        return float(torch.finfo(x.dtype).eps) if x.is_floating_point() else 2.0**-52
    dt = getattr(x, "dtype", None)
    if isinstance(dt, np.dtype) and dt.kind == "f":
        return float(np.finfo(dt).eps)
    return 2.0**-52


def prob_tol(*inputs: Any) -> float:
    """:data:`PROB_TOL`, or ``4 eps`` of the lowest-precision input if that is larger."""
    return max(PROB_TOL, 4 * max((input_eps(x) for x in inputs), default=0.0))


def check_finite(t: torch.Tensor, field: str, *, locate: bool = True,
                 error: type[MDPValidationError] = MDPValidationError) -> None:
    """Every entry (every stored value of a sparse tensor) is finite; the error names the
    first bad index and value if ``locate``."""
    with torch.no_grad():
        vals = t.coalesce().values() if t.is_sparse else t.detach()
        bad = ~torch.isfinite(vals)
        if not bad.any():
            return
        if not locate:
            raise error(field, "must be finite")
        pos = _first(bad)
        idx = tuple(int(i) for i in t.coalesce().indices()[:, pos[0]]) if t.is_sparse else pos
        raise error(field, "must be finite", idx, float(vals[pos]))


def check_shape(t: torch.Tensor, field: str, shape: tuple) -> None:
    if tuple(t.shape) != tuple(shape):
        raise MDPValidationError(field, f"expected shape {tuple(shape)}", value=tuple(t.shape))


def bool_mask(x: Any, field: str, shape: tuple) -> torch.Tensor:
    """A boolean mask of ``shape`` from bools or 0/1 numbers (list, array or tensor)."""
    t = real_array(x.detach() if torch.is_tensor(x) else x, field, expected="boolean (0/1)")
    t = t.to_dense() if t.is_sparse else t
    check_shape(t, field, shape)
    if t.dtype != torch.bool:
        nonbin = ~((t == 0) | (t == 1))
        if nonbin.any():
            idx = _first(nonbin)
            raise MDPValidationError(field, "must be boolean (0/1)", idx, t[idx].item())
        t = t != 0
    return t.clone().contiguous()


def probabilities(x: Any, field: str, shape: tuple | None = None, *,
                  trailing: bool = False) -> torch.Tensor:
    """A float64 tensor of probabilities: finite entries in ``[0, 1]`` (autograd kept).
    ``shape``: the exact shape, or the trailing dimensions if ``trailing``."""
    p = as_tensor(x, field)
    p = p.to_dense() if p.is_sparse else p
    if shape is not None:
        got = tuple(p.shape[p.dim() - len(shape):]) if trailing else tuple(p.shape)
        if got != tuple(shape) or p.dim() < len(shape):
            what = "trailing dimensions" if trailing else "shape"
            raise MDPValidationError(field, f"expected {what} {list(shape)}",
                                     value=tuple(p.shape))
    with torch.no_grad():
        d = p.detach()
        bad = ~torch.isfinite(d) | (d < 0) | (d > 1)
    if bad.any():
        idx = _first(bad)
        raise MDPValidationError(field, "must lie in [0, 1]", idx if len(idx) > 1 else idx[0],
                                 float(d[idx]))
    return p


def distribution(x: Any, field: str, size: int, tol: float | None = None) -> torch.Tensor:
    """A probability distribution ``[size]`` (an owned float64 copy): finite,
    non-negative, summing to 1 within ``tol`` (default :func:`prob_tol` of ``x``)."""
    tol = prob_tol(x) if tol is None else tol
    p = dense(x, field)
    check_shape(p, field, (size,))
    check_finite(p, field)
    if (p < 0).any():
        s = int((p < 0).nonzero()[0, 0])
        raise MDPValidationError(field, "must be non-negative", s, float(p[s]))
    total = float(p.sum())
    if abs(total - 1) > tol:
        raise MDPValidationError(field, "must sum to 1", value=total)
    return p / total if abs(total - 1) > RENORMALIZE_ABOVE else p


def stochastic_rows(m: torch.Tensor, field: str, what: str = "row",
                    tol: float = PROB_TOL, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Check that the rows (last dimension) of ``m`` sum to 1 within ``tol`` (only the
    rows where the mask ``rows`` is True, if given); returns the row sums."""
    sums = torch.sparse.sum(m, dim=m.dim() - 1).to_dense() if m.is_sparse and m._nnz() else (
        torch.zeros(m.shape[:-1], dtype=m.dtype) if m.is_sparse else m.sum(-1))
    bad = (sums - 1).abs() > tol
    if rows is not None:
        bad &= rows
    if bad.any():
        idx = _first(bad)
        raise MDPValidationError(field, f"{what} must sum to 1",
                                 idx if len(idx) > 1 else idx[0], float(sums[idx]))
    return sums


def check_policy_values(mdp, policy: torch.Tensor, field: str = "policy",
                        tol: float | None = None) -> None:
    """Check the values of a policy ``[..., S, A]`` of ``mdp`` (shapes are the caller's
    business): finite, non-negative, exactly 0 on disallowed actions, and summing to 1
    over the actions of every state within ``tol`` (default ``PROB_TOL``)."""
    with torch.no_grad():
        p = policy.detach()
        check_finite(p, field)
        for bad, message in ((p < 0, "probabilities must be non-negative"),
                             ((p != 0) & ~mdp.allowed,
                              "disallowed actions must have probability 0")):
            if bad.any():
                i = _first(bad)
                raise MDPValidationError(field, message, i, float(p[i]))
        sums = p.sum(-1)
        bad = (sums - 1).abs() > (PROB_TOL if tol is None else tol)
        if bad.any():
            i = _first(bad)
            raise MDPValidationError(field, "must sum to 1 over the actions of each state",
                                     i, float(sums[i]))


# ---------------------------------------------------------------------- scalars
def real_scalar(x: Any, field: str) -> float:
    """A real number (int, float, numpy or 0-d tensor scalar); not a bool or a string."""
    if isinstance(x, (bool, np.bool_)):
        raise MDPValidationError(field, "must be a number, not a bool", value=x)
    if torch.is_tensor(x) or isinstance(x, np.ndarray):
        if x.ndim != 0 or x.dtype in (torch.bool, np.bool_) or (
                torch.is_tensor(x) and x.is_complex()) or (
                isinstance(x, np.ndarray) and x.dtype.kind not in "iuf"):
            raise MDPValidationError(field, "must be a real number", value=x)
        return float(x)
    if not isinstance(x, (int, float, np.integer, np.floating)):
        raise MDPValidationError(field, "must be a number", value=x)
    return float(x)


def positive_number(x: Any, field: str, *, allow_zero: bool = False) -> float:
    """A finite number ``> 0`` (``>= 0`` with ``allow_zero``)."""
    v = real_scalar(x, field)
    if not (np.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
        what = "non-negative" if allow_zero else "positive"
        raise MDPValidationError(field, f"must be a {what} finite number", value=x)
    return v


def positive_int(x: Any, field: str, *, minimum: int = 1,
                 error: type[MDPValidationError] = MDPValidationError) -> int:
    """An int (Python or numpy, not a bool) of at least ``minimum`` (default 1)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < minimum:
        raise error(field, "must be a positive int" if minimum == 1 else
                    f"must be an int >= {minimum}", value=x)
    return int(x)


def check_horizon(horizon: Any, field: str = "horizon", *, num_states: int = 1,
                  num_actions: int = 1) -> int:
    """A finite horizon: a positive int of at most ``MAX_HORIZON`` whose ``[H, S, A]``
    policy has at most ``MAX_POLICY_ELEMENTS`` entries."""
    if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, (int, np.integer)) \
            or horizon <= 0:
        raise MDPValidationError(field, "must be a positive int or None", value=horizon)
    h = int(horizon)
    if h > MAX_HORIZON:
        raise MDPValidationError(field, f"at most {MAX_HORIZON:,} steps (finite-horizon "
                                 "planning is a loop over the steps)", value=horizon)
    if h * num_states * num_actions > MAX_POLICY_ELEMENTS:
        raise MDPValidationError(
            field, f"a [{h}, {num_states}, {num_actions}] policy would have more than "
            f"{MAX_POLICY_ELEMENTS:,} entries (2 GiB): use a shorter horizon or "
            "horizon=None", value=horizon)
    return h


def check_seed(seed: Any) -> None:
    """A seed (:mod:`rimeo_ppl.seeding`): an int in ``[0, 2**64)``, a torch.Generator or
    None."""
    if seed is None or isinstance(seed, torch.Generator):
        return
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise MDPValidationError("seed", "expected an int, a torch.Generator or None",
                                 value=seed)
    if seed < 0 or seed >= 2**64:
        raise MDPValidationError("seed", "must be in [0, 2**64)", value=int(seed))
