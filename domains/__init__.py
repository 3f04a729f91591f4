"""The paper's evaluation domains, built on rimeo_ppl (never the reverse).

* :mod:`rimeo_ppl.domains.onion_sorting`: post-harvest onion sorting (Section 6, Figs. 1 and 3).
* :mod:`rimeo_ppl.domains.perimeter_patrol`: a patroller in a hallway (Section 6, Fig. 4).

Each domain module exposes ``mdp()``, ``factored()``, ``true_theta()``,
``expert_policy()``, ``true_reliability(noise)`` and ``simulate(...)``; the shared
simulated perception (Eq. 6) lives in :mod:`rimeo_ppl.domains.common`.  Choices and departures from
the paper and the authors' code are documented in ``domains/README.md``.
"""
