"""The paper's evaluation domains, built on rimeo_ppl (never the reverse).

* :mod:`rimeo_ppl.domains.onion_sorting`: post-harvest onion sorting (Section 6, Figs. 1 and 3).
* :mod:`rimeo_ppl.domains.perimeter_patrol`: a patroller in a hallway (Section 6, Fig. 4).

Each domain module exposes ``problem()``, the domain as a
:class:`rimeo_ppl.problem.TabularProblem` (its MDP, true reward, expert, simulated Eq. 6
perception and hooks: evaluations, figures, recorded data), ``factored()``, and the
problem's methods as functions (``mdp()``, ``true_theta()``, ``expert_policy()``,
``true_reliability(noise)``, ``simulate(...)``, ``labelled(...)``).  The recording cache
shared by the recorded domains is :mod:`rimeo_ppl.domains.recording`.  Choices and
departures from the paper and the authors' code are documented in ``domains/README.md``.
"""
