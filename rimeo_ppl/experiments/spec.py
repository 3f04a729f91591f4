"""What an experiment is: :class:`ExperimentSpec`, the named experiments (the paper's
figures) and learner options by name.  The run directory's files: ``docs/experiments.md``."""

from __future__ import annotations

import hashlib
import importlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from ..errors import LearnerOptionError, RimeoError
from ..jsonio import json_ready

__all__ = ["EVALUATIONS", "EXPERIMENTS", "ORACLES", "Cell", "ExperimentError", "ExperimentSpec",
           "UnknownExperimentError", "check_labelled",
           "check_learners", "config_key", "experiment", "learner_kwargs", "learner_options",
           "load_domain", "spec_from_config"]

#: Methods given the true ``P(psi)`` (option ``reliability``) in every run.
ORACLES = ("robust-oracle", "rimeo-ml-oracle")
#: ``ExperimentSpec.evaluate`` -> (function in the domain's ``sim`` module, result key).
EVALUATIONS = {"sorting": ("evaluate_sorting", "sorting"),
               "breach": ("evaluate_breach", "breach")}


class ExperimentError(RimeoError, ValueError):
    """A bad experiment: its spec, grid or options, or runs that do not merge (the
    message names what is wrong)."""


class UnknownExperimentError(ExperimentError, KeyError):
    """No named experiment of that name."""


@dataclass
class ExperimentSpec:
    """What an experiment runs.

    Attributes:
        name: the experiment key (``onion-sim``, ``patrol-sim``, ...).
        domain: importable module path of the domain (``rimeo_ppl.domains.onion_sorting``),
            or an object with the same interface (``mdp()``, ``expert_policy()``,
            ``true_reliability(noise)``, ``simulate(...)``), e.g. a
            :class:`rimeo_ppl.interop.TabularProblem`.
        methods: method keys (see :func:`rimeo_ppl.learners.make_learner`).
        runs, sessions, trajectories, length: sizes (trajectories per session, steps each).
        noise: the synthetic perception noise passed to the domain's ``simulate``.
        seed: base seed; run ``r`` uses ``seed + r``.
        data: ``"sim"`` (the domain's synthetic noise) or ``"recorded"`` (a domain's
            ``recorded_sessions`` hook, e.g. PyBullet demonstrations; the reference
            ``P(psi)`` for KL and the robust oracle is then the domain's
            ``recorded_reliability`` if it has one, else ``true_reliability(noise)``).
        learner_options: keyword arguments for every learner.
        method_options: ``{method: {option: value}}``, keyword arguments for one method's
            learner (over ``learner_options``).
        evaluate: ``None``, ``"sorting"`` or ``"breach"``: evaluate each method's final
            policy (and the expert's) in the domain's simulation (``docs/experiments.md``).
        evaluate_options: keyword arguments for the evaluation function.
        labelled: labelled trajectories (observed and true pairs, on a seed disjoint from
            the run's data) given to each learner's ``calibrate`` before its first session.
    """

    name: str
    domain: Any
    methods: Sequence[str]
    runs: int
    sessions: int
    trajectories: int
    length: int
    noise: float = 0.3
    seed: int = 0
    data: str = "sim"
    learner_options: dict = field(default_factory=dict)
    method_options: dict = field(default_factory=dict)
    evaluate: str | None = None
    evaluate_options: dict = field(default_factory=dict)
    labelled: int = 0

    @property
    def domain_name(self) -> str:
        """The domain's module path, or the ``name`` of a domain object."""
        if isinstance(self.domain, str):
            return self.domain
        return str(getattr(self.domain, "name", type(self.domain).__name__))

    def config(self) -> dict:
        """The spec as plain JSON data (a domain object by its name; ``labelled`` only
        when there are labelled steps, so unlabelled configurations keep their key)."""
        cfg = {f.name: getattr(self, f.name) for f in fields(self)}
        cfg["domain"] = self.domain_name
        cfg["methods"] = list(self.methods)
        cfg["learner_options"] = json_ready(self.learner_options)
        cfg["method_options"] = {m: json_ready(o) for m, o in self.method_options.items()}
        cfg["evaluate_options"] = json_ready(self.evaluate_options)
        if not self.labelled:
            del cfg["labelled"]
        return cfg


@dataclass
class Cell:
    """One experiment of an execution: its spec, its output folder (``None``: results in
    memory only, no shards) and a label for messages (a sweep's cell: its ``params``)."""

    spec: ExperimentSpec
    out: Path | None = None
    label: str = ""
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        self.label = self.label or self.spec.name


def load_domain(domain):
    """The domain of a spec: its module imported, or the object itself."""
    return importlib.import_module(domain) if isinstance(domain, str) else domain


def config_key(config: dict) -> str:
    """What a run's result depends on: a digest of the spec's config without ``runs``
    (run ``r`` of a 10-run and of a 50-run experiment are the same run)."""
    rest = {k: v for k, v in config.items() if k != "runs"}
    text = json.dumps(rest, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def spec_from_config(config: dict) -> ExperimentSpec:
    """The spec of a config (:meth:`ExperimentSpec.config`); its domain must be an
    importable module path (a domain object is saved by its name only)."""
    names = {f.name for f in fields(ExperimentSpec)}
    spec = ExperimentSpec(**{k: v for k, v in config.items() if k in names})
    spec.methods = tuple(spec.methods)
    try:
        load_domain(spec.domain)
    except ImportError as exc:
        raise ExperimentError(f"the runs' domain {spec.domain!r} is not an importable module "
                         f"(a domain object): pass spec=") from exc
    return spec


def learner_kwargs(spec: ExperimentSpec, method: str, reliability) -> dict:
    """A method's learner options in ``spec``.  Every learner plans over the experiment's
    trajectory length (recorded segments may be shorter in the first session than later);
    the oracles are given the reference ``reliability``."""
    options = {"horizon": spec.length, **spec.learner_options,
               **spec.method_options.get(method, {})}
    if method in ORACLES:
        options["reliability"] = reliability
    return options


def check_labelled(spec: ExperimentSpec) -> None:
    """``spec.labelled`` is a count, and every method can take labelled steps (a learner
    with ``calibrate(noisy, truth)``); :class:`LearnerOptionError` otherwise."""
    from ..learners import METHODS

    k = spec.labelled
    if not isinstance(k, int) or isinstance(k, bool) or k < 0:
        raise LearnerOptionError("labelled", "expected a number of labelled trajectories "
                                 ">= 0", value=k)
    without = [m for m in spec.methods if m in METHODS and not callable(
        getattr(METHODS[m], "calibrate", None))]
    if k and without:
        able = [m for m, cls in METHODS.items() if callable(getattr(cls, "calibrate", None))]
        raise LearnerOptionError("labelled", f"learner(s) {', '.join(without)} of "
                                 f"{spec.name} take no labelled steps (no calibrate(noisy, "
                                 f"truth)); choose among {', '.join(able)} or drop "
                                 f"--labelled", value=k)


def check_learners(spec: ExperimentSpec, where: str = "") -> None:
    """Build each learner once with its options, before any run: the learners' own
    checks, as an :class:`ExperimentError` naming the method (and ``where``, a sweep's cell)."""
    from ..learners import make_learner

    dom = load_domain(spec.domain)
    mdp = dom.mdp()
    for m in spec.methods:
        try:
            make_learner(m, mdp, seed=0, **learner_kwargs(spec, m, dom.true_reliability(
                spec.noise)))
        except (TypeError, ValueError) as exc:
            raise ExperimentError(f"--option for {m}{where}: {exc}") from None


def learner_options(methods: Sequence[str], options: Sequence[tuple]) -> dict[str, dict]:
    """Per-method learner options from ``(method or None, key, value)`` (``--option``),
    checked by name and type against each method's options (:class:`ExperimentError`)."""
    from ..learners import METHODS

    per: dict[str, dict] = {m: {} for m in methods}
    for method, key, value in options:
        targets = [method] if method else list(methods)
        if method and method not in methods:
            raise ExperimentError(f"--option {method}:{key}: {method!r} is not among the "
                             f"selected methods ({', '.join(methods)})")
        has = [m for m in targets if key in METHODS[m]._options]
        if not has:
            known = sorted({k for m in targets for k in METHODS[m]._options})
            raise ExperimentError(f"--option {key}: not an option of {', '.join(targets)} "
                             f"(known: {', '.join(known)})")
        for m in has:
            try:
                per[m][key] = _like(METHODS[m]._options[key], value)
            except ExperimentError as exc:
                raise ExperimentError(f"--option {key}={json.dumps(value)} for {m}: {exc}"
                                      ) from None
    return {m: o for m, o in per.items() if o}


def _like(default, value):
    """``value`` in the type of an option's ``default`` (int -> float and list -> tuple
    allowed; a ``None`` default accepts anything the learner takes)."""
    if default is None or value is None:
        return value
    kind = type(default)
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind in (tuple, list):
        ok = isinstance(value, (list, tuple)) and len(value) == len(default)
        value = kind(value) if ok else value
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise ExperimentError(f"expects a {kind.__name__} like {json.dumps(default)}")
    return value


def _named(name: str, domain: str, methods: str, length: int, **kw) -> ExperimentSpec:
    return ExperimentSpec(name=name, domain=f"rimeo_ppl.domains.{domain}",
                          methods=tuple(methods.split(",")), sessions=20, trajectories=2,
                          length=length, **kw)


_SIM = "rimeo,rifom,rimeo-bayes,rimeo-ml,mlirl"
_REC = "rimeo,rifom,rimeo-ml,mlirl,airl"
#: The paper's settings, each 20 sessions of 2 trajectories.  onion-sim is Fig. 3 left
#: (noise 0.3 on BlemishedOnion, OnionToBin, OnionToTable) and patrol-sim Fig. 4 middle
#: (noise 0.3 on MoveForward and TurnRight).  The recorded ones use PyBullet
#: demonstrations, cached on disk; each run records its own data under seed + run, hence
#: fewer runs, and the noise only sets the reference P(psi) of the KL column.
#: onion-pybullet is Fig. 3 middle; patrol-pybullet is Fig. 4 right, on in-view segments
#: of at most 5 steps, with the breach success rate of each final policy (evaluate_breach,
#: 20 trials); onion-sorting is Fig. 3 right, 6 collections of 4 onions (2 blemished)
#: sorted by each final policy.
EXPERIMENTS: dict[str, ExperimentSpec] = {
    "onion-sim": _named("onion-sim", "onion_sorting", _SIM, 3, runs=50, noise=0.3),
    "patrol-sim": _named("patrol-sim", "perimeter_patrol", _SIM, 5, runs=50, noise=0.3),
    "onion-pybullet": _named("onion-pybullet", "onion_sorting", _REC + ",i2rl", 3, runs=10,
                             data="recorded"),
    "patrol-pybullet": _named("patrol-pybullet", "perimeter_patrol", _REC + ",i2rl", 5,
                              runs=10, data="recorded", evaluate="breach"),
    "onion-sorting": _named("onion-sorting", "onion_sorting", _REC, 3, runs=5,
                            data="recorded", evaluate="sorting"),
}


def experiment(name: str, **overrides) -> ExperimentSpec:
    """The named experiment's spec, with any field overridden (``None`` keeps the default)."""
    if name not in EXPERIMENTS:
        raise UnknownExperimentError(f"unknown experiment {name!r}; choose from "
                                     f"{sorted(EXPERIMENTS)}")
    return replace(EXPERIMENTS[name], **{k: v for k, v in overrides.items() if v is not None})
