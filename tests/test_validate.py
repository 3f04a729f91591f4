"""Tests of rimeo_ppl.validate: each check once, typed errors naming field, index, value."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from rimeo_ppl import validate as V
from rimeo_ppl.errors import DataValidationError, MDPValidationError
from rimeo_ppl.models.observation import KnownObservation


@pytest.mark.parametrize("x,substr", [
    ([[1.0], [1.0, 2.0]], "ragged or non-numeric"), (np.array(["a"]), "non-numeric"),
    ([None, 1.0], "non-numeric"), (torch.ones(2, dtype=torch.complex64), "complex"),
    ([0, 10**25], "int64 range"),
])
def test_real_array_refuses_what_is_not_real_numbers(x, substr):
    with pytest.raises(MDPValidationError, match=f"^x: .*{substr}") as e:
        V.real_array(x, "x")
    assert type(e.value) is MDPValidationError and e.value.field == "x"
    with pytest.raises(DataValidationError, match="; expected numbers"):
        V.real_array(x, "x", error=DataValidationError, expected="numbers")


def test_real_array_keeps_dtypes_and_converts_uint64():
    assert V.real_array([1, 2], "x").dtype == torch.int64
    assert V.real_array(np.array([1.5], np.float32), "x").dtype == torch.float32
    small = V.real_array(np.array([1, 2], np.uint64), "x")
    big = V.real_array(np.array([2**63 + 5], np.uint64), "x")
    assert small.dtype == torch.int64 and big.dtype == torch.float64 and big[0] > 0
    t = torch.tensor([1.0, 2.0], requires_grad=True)
    assert V.as_tensor(t, "t").requires_grad  # autograd kept
    d = V.dense(t, "t")
    assert not d.requires_grad and d.data_ptr() != t.data_ptr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's "sparse CSR is beta"
        s = V.as_tensor(torch.eye(3).to_sparse_csr(), "s")
    assert s.layout == torch.sparse_coo and s.dtype == torch.float64


def test_probabilities_distribution_and_rows_name_the_first_bad_entry():
    with pytest.raises(MDPValidationError, match=r"p\[1\]: must lie in \[0, 1\] \(got 1.5\)"):
        V.probabilities([0.5, 1.5], "p")
    with pytest.raises(MDPValidationError, match=r"p\[1, 0\]: must lie"):
        V.probabilities([[0.5, 0.5], [float("nan"), 0.5]], "p", (2,), trailing=True)
    with pytest.raises(MDPValidationError, match=r"expected trailing dimensions \[3\]"):
        V.probabilities([0.5, 0.5], "p", (3,), trailing=True)
    with pytest.raises(MDPValidationError, match="p: must sum to 1"):
        V.distribution([0.5, 0.6], "p", 2)
    with pytest.raises(MDPValidationError, match=r"p\[0\]: must be non-negative"):
        V.distribution([-0.5, 1.5], "p", 2)
    off = torch.tensor([0.5, 0.5 + 5e-7], dtype=torch.float64)
    assert float(V.distribution(off, "p", 2).sum()) == pytest.approx(1.0, abs=1e-15)
    exact = torch.tensor([0.25, 0.75], dtype=torch.float64)
    assert torch.equal(V.distribution(exact, "p", 2), exact)  # bit for bit
    m = torch.tensor([[0.5, 0.5], [0.7, 0.7]], dtype=torch.float64)
    with pytest.raises(MDPValidationError, match=r"m\[1\]: row must sum to 1 \(got 1.4\)"):
        V.stochastic_rows(m, "m")
    V.stochastic_rows(m, "m", rows=torch.tensor([True, False]))  # only the rows asked


def test_one_row_tolerance_for_confusion_matrices():
    """KnownObservation uses PROB_TOL like transitions (was 1e-8) and renormalizes."""
    m = torch.tensor([[0.9, 0.1 + 5e-7], [0.2, 0.8]], dtype=torch.float64)
    known = KnownObservation(m)
    assert torch.allclose(known.parameters()["matrix"].sum(-1), torch.ones(2, dtype=torch.float64),
                          rtol=0, atol=1e-15)
    with pytest.raises(MDPValidationError, match=r"matrix\[0\]: rows \(ground truth\) must"):
        KnownObservation(torch.tensor([[0.9, 0.1 + 2 * V.PROB_TOL], [0.2, 0.8]]))
    exact = torch.tensor([[0.5, 0.5], [0.25, 0.75]], dtype=torch.float64)
    assert torch.equal(KnownObservation(exact).parameters()["matrix"], exact.log().exp())


@pytest.mark.parametrize("x", [0, -1, 1.0, True, np.bool_(True), "3", None])
def test_positive_int_refuses(x):
    with pytest.raises(MDPValidationError, match="n: must be a positive int"):
        V.positive_int(x, "n")


def test_ints_numbers_seeds_and_horizons():
    assert V.positive_int(np.int64(3), "n") == 3 and type(V.positive_int(3, "n")) is int
    assert V.positive_int(0, "n", minimum=0) == 0
    with pytest.raises(DataValidationError, match="n: must be an int >= 2"):
        V.positive_int(1, "n", minimum=2, error=DataValidationError)
    assert V.positive_number(0, "x", allow_zero=True) == 0.0
    for bad in (0, float("inf"), float("nan"), True, "1"):
        with pytest.raises(MDPValidationError, match="^x: must be"):
            V.positive_number(bad, "x")
    for seed in (None, 0, np.uint64(2**64 - 1), torch.Generator()):
        V.check_seed(seed)
    for bad in (-1, 2**64, 1.0, True, "0"):
        with pytest.raises(MDPValidationError, match="^seed: "):
            V.check_seed(bad)
    assert V.check_horizon(np.int64(5)) == 5
    with pytest.raises(MDPValidationError, match="more than"):
        V.check_horizon(1000, num_states=10**4, num_actions=10**2)


def test_check_mdp_names_what_was_passed_instead(make_mdp):
    mdp = make_mdp()
    assert V.check_mdp(mdp) is mdp

    class Problem:
        def mdp(self):
            return mdp

    with pytest.raises(MDPValidationError, match=r"mdp: expected a TabularMDP; a Problem's "
                       r"MDP is its .mdp\(\) \(got 'Problem'\)"):
        V.check_mdp(Problem())
    with pytest.raises(MDPValidationError, match=r"call the method: .mdp\(\)"):
        V.check_mdp(Problem().mdp, "model")


def test_with_horizon_checks_only_the_horizon_and_shares_the_checked_arrays(make_mdp):
    mdp = make_mdp()
    inf = mdp.with_horizon(None)
    assert inf.horizon is None and mdp.horizon is not None
    assert inf.transitions is mdp.transitions and inf.fingerprint() != mdp.fingerprint()
    assert mdp.with_horizon(mdp.horizon).fingerprint() == mdp.fingerprint()
    with pytest.raises(MDPValidationError, match="horizon: must be a positive int"):
        mdp.with_horizon(0)
