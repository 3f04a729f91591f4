"""Learner files: the state's named arrays in a ``.npz`` (no pickle) with a JSON header.

The header names the format version, the learner class and method, the seed, the
options and the MDP (shapes and fingerprint) and holds the arrays' checksum.  ``load``
trusts nothing in a file: every failure is a :class:`LearnerStateError` naming the file
and what is wrong (``docs/errors.md``).  Format 3 names the arrays by the state's fields
(:mod:`rimeo_ppl.learners.state`); formats 1 (no checksum) and 2 are still read.
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from ..data import _as_path, _digest, atomic_write, read_npz
from ..errors import CorruptFileError, LearnerStateError, MDPValidationError
from ..jsonio import json_ready
from ..mdp import TabularMDP, mdp_type_error

__all__ = ["STATE_VERSION", "load", "save"]

#: Version of the saved learner-state format (3: arrays named by the typed state's fields;
#: 2 adds the checksum to 1).
STATE_VERSION = 3
_READABLE_VERSIONS = (1, 2, 3)
_MDP_SHAPES = ("num_states", "num_actions", "num_reward_features", "num_obs_features")


def _header(learner) -> dict:
    mdp = learner.mdp
    return {"format_version": STATE_VERSION, "class": type(learner).__name__,
            "method": learner.method, "seed": learner.seed,
            "options": json_ready(learner.options, strict=True),
            "mdp": {**{k: getattr(mdp, k) for k in _MDP_SHAPES},
                    "fingerprint": mdp.fingerprint()}}


def save(learner, path: str | os.PathLike) -> None:
    """Write ``learner``'s state atomically (:func:`rimeo_ppl.data.atomic_write`)."""
    path = _as_path(path)
    arrays = {f"state/{k}": v.detach().cpu().numpy()
              for k, v in learner.state.to_arrays().items()}
    header = _header(learner)
    header["state_sha256"] = _digest(sorted(arrays.items()))
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


def load(cls, path, mdp: TabularMDP, objects: dict):
    """A learner of ``cls`` (or a subclass named by the file) restored from ``path``.

    Checks the file (a readable ``.npz`` without pickle, a well-formed header), the
    version, the class, that ``mdp`` is the saved one, the options (as at construction;
    ``objects`` must match their saved descriptions), the checksum, and the state
    (``learner.check_state``); never returns a partial learner.
    """
    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    path = _as_path(path)

    def fail(message: str, where: str = "file") -> LearnerStateError:
        return LearnerStateError(f"{path}: {message}", path=path, field=where)

    header, raw = _read(path, fail)
    learner = _build(cls, header, mdp, objects, fail)
    others = sorted(k for k in raw if k != "header" and not k.startswith("state/"))
    if others:
        raise fail(f"unexpected arrays {others}", "state")
    arrays = {k: v for k, v in raw.items() if k.startswith("state/")}
    version = header["format_version"]
    if version >= 2 and header.get("state_sha256") != _digest(sorted(arrays.items())):
        raise fail("state checksum mismatch: the file is corrupt or was edited",
                   "header.state_sha256")
    for k, v in arrays.items():
        if v.dtype.kind not in "biuf" or v.dtype.byteorder not in "=|":
            raise fail(f"{k}: unsupported dtype {v.dtype}", k)
    named = {k[len("state/"):]: torch.from_numpy(v) for k, v in arrays.items()}
    template = learner.initial_state()
    if version < 3:
        named = _from_version_2(template, named)
    try:
        state = template.from_arrays(named)
        learner.check_state(state)
    except LearnerStateError as exc:
        raise LearnerStateError(f"{path}: {exc} (format_version {version})", path=path,
                                field=exc.field) from None
    learner.state = state
    return learner


def _from_version_2(template, named: dict) -> dict:
    """Format 1-2 arrays under format 3's names."""
    renames = getattr(template, "V2_NAMES", {})
    out = {renames.get(k, k): v for k, v in named.items()}
    ref = template.to_arrays()
    for name in getattr(template, "V2_DEFAULTS", ()):
        out.setdefault(name, ref[name])
    return out


def _read(path, fail) -> tuple[dict, dict[str, np.ndarray]]:
    if not path.exists():
        raise fail("file not found")
    if not path.is_file():
        raise fail("not a regular file")
    try:
        raw = read_npz(path)
    except FileNotFoundError as exc:  # removed meanwhile
        raise fail("file not found") from exc
    except CorruptFileError as exc:
        raise fail(f"not a learner state file or corrupt ({exc})") from None
    except OSError as exc:
        raise fail(f"cannot read ({exc})") from exc
    return _parse_header(raw, fail), raw


def _build(cls, header: dict, mdp: TabularMDP, objects: dict, fail):
    """The learner of the header's class, seed and options, for ``mdp``."""
    target = _resolve_class(cls, header["class"], fail)
    if header["method"] != target.method:
        raise fail(f"header method {header['method']!r} does not match class "
                   f"{header['class']} ({target.method!r})", "header.method")
    saved = header["mdp"]
    for k in _MDP_SHAPES:
        if saved[k] != getattr(mdp, k):
            raise fail(f"saved for an MDP with {k}={saved[k]}, this MDP has "
                       f"{getattr(mdp, k)}", f"header.mdp.{k}")
    if saved["fingerprint"] != mdp.fingerprint():
        raise fail("the MDP's fingerprint differs from the saved one (same shapes, "
                   "different transitions/features)", "header.mdp.fingerprint")
    for key in objects:
        if key not in header["options"]:
            raise MDPValidationError(key, f"not an option of the saved {target.__name__}")
    try:
        learner = target(mdp, seed=header["seed"], **{**header["options"], **objects})
    except (MDPValidationError, TypeError, ValueError) as exc:
        raise fail(f"the saved options or seed are not valid for {target.__name__} "
                   f"({exc})", "header.options") from exc
    given = json_ready(learner.options, strict=True)
    for key in objects:
        if given[key] != header["options"][key]:
            raise fail(f"the given {key} differs from the saved one", f"header.options.{key}")
    return learner


def _parse_header(raw: dict[str, np.ndarray], fail) -> dict:
    """The JSON header of a state file, checked for the keys and types ``load`` uses."""
    if "header" not in raw:
        raise fail("not a learner state file (no header)", "header")
    h = raw["header"]
    if h.dtype != np.uint8 or h.ndim != 1:
        raise fail("malformed header array", "header")
    try:
        header = json.loads(h.tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError):
        raise fail("the header is not valid JSON", "header") from None
    if not isinstance(header, dict):
        raise fail("the header is not a JSON object", "header")
    version = header.get("format_version")
    if type(version) is not int or version not in _READABLE_VERSIONS:
        raise fail(f"format_version {version!r} is not supported (this version reads "
                   f"{', '.join(map(str, _READABLE_VERSIONS))})", "header.format_version")
    types = {"class": str, "method": str, "seed": int, "options": dict, "mdp": dict}
    for key, typ in types.items():
        if key not in header:
            raise fail(f"the header has no {key!r}", f"header.{key}")
        if type(header[key]) is not typ:
            raise fail(f"header {key!r} must be a {typ.__name__}, got "
                       f"{type(header[key]).__name__}", f"header.{key}")
    for key in _MDP_SHAPES:
        if type(header["mdp"].get(key)) is not int:
            raise fail(f"header mdp.{key} must be an int", f"header.mdp.{key}")
    if type(header["mdp"].get("fingerprint")) is not str:
        raise fail("header mdp.fingerprint must be a string", "header.mdp.fingerprint")
    if version >= 2 and type(header.get("state_sha256")) is not str:
        raise fail("the header has no state checksum", "header.state_sha256")
    return header


def _resolve_class(cls, name: str, fail):
    from . import LEARNER_CLASSES

    if cls.method != "base" and name == cls.__name__:  # a concrete learner class
        return cls
    if name not in LEARNER_CLASSES:
        raise fail(f"unknown learner class {name!r}", "header.class")
    target = LEARNER_CLASSES[name]
    if not issubclass(target, cls):
        raise fail(f"holds a {name}, not a {cls.__name__}", "header.class")
    return target
