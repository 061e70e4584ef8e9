"""cost_volume(rules="manydepth"): ManyDepth's matching rules, in both
backends, against the plain-torch transcription of ManyDepth's matching in
manydepth_reference.py. Its gradcheck and float32 cases are in
test_op_contracts.py (variants "manydepth")."""

import pytest
import torch
from helpers import BACKENDS, assert_backends_agree_in_gradient, cost_volume_case, requires_cpp
from manydepth_reference import manydepth_matching

import mfdgeo.ops as ops


def make_case(B=2, S=1, C=6, h=12, w=16, D=24, seed=0, max_translation=0.4, zero_views=()):
    current, lookups, K, T, bins, _ = cost_volume_case(
        B=B,
        S=S,
        C=C,
        H=h,
        W=w,
        D=D,
        seed=seed,
        max_translation=max_translation,
        bins_range=(0.3, 12.0),
    )
    for b, s in zero_views:
        T[b, s] = 0
    return current, lookups, K, T, bins


CASES = {
    "one_view": {},
    "two_views": {"S": 2, "seed": 1},
    "large_motion": {"S": 2, "max_translation": 3.0, "seed": 2},
    "zero_pose_sample": {"B": 3, "zero_views": [(1, 0)], "seed": 3},
    "zero_pose_one_of_two": {"S": 2, "zero_views": [(0, 1)], "seed": 4},
    "odd_sizes": {"h": 9, "w": 13, "C": 3, "D": 7, "seed": 5},
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", list(CASES))
def test_matches_manydepth_matching(name, backend):
    current, lookups, K, T, bins = make_case(**CASES[name])
    filled_md, raw_md, counts_md, confidence_md, argmin_md = manydepth_matching(
        current, lookups, T, K, bins
    )
    cost, count = ops.cost_volume(current, lookups, K, T, bins, rules="manydepth", backend=backend)
    torch.testing.assert_close(count.to(torch.float64), counts_md, rtol=0, atol=0)
    torch.testing.assert_close(cost, raw_md, rtol=1e-12, atol=1e-12)
    filled, confidence, lowest = ops.postprocess_cost_volume(cost, count, bins, rules="manydepth")
    torch.testing.assert_close(filled, filled_md, rtol=1e-12, atol=1e-12)
    assert torch.equal(confidence[:, 0], confidence_md)
    assert torch.equal(lowest[:, 0], bins[argmin_md])


def test_rules_differ_where_manydepth_differs():
    """The case is chosen so that each of ManyDepth's rules matters: without
    the rule flag the volumes differ (otherwise the test above proves nothing)."""
    current, lookups, K, T, bins = make_case(S=2, max_translation=3.0, seed=2)
    ours, ours_count = ops.cost_volume(current, lookups, K, T, bins, backend="reference")
    md, md_count = ops.cost_volume(current, lookups, K, T, bins, rules="manydepth")
    assert (md_count > ours_count).any()  # the wider window and no behind-camera test
    assert not torch.equal(ours, md)


@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_pose_sample_is_all_missing_and_accepted(backend):
    current, lookups, K, T, bins = make_case(B=2, S=1, zero_views=[(0, 0)])
    cost, count = ops.cost_volume(current, lookups, K, T, bins, rules="manydepth", backend=backend)
    assert count[0].sum() == 0 and cost[0].abs().sum() == 0
    assert count[1].sum() > 0
    _, confidence, _ = ops.postprocess_cost_volume(cost, count, bins, rules="manydepth")
    assert not confidence[0].any()


@requires_cpp
def test_view_with_zero_error_is_not_counted():
    """An all-zero target against an all-zero first source: every valid match
    of that view has error exactly 0, which ManyDepth does not count."""
    _, _, K, T2, bins = make_case(B=1, S=2, D=4)
    current = torch.zeros(1, 6, 12, 16, dtype=torch.float64)
    second = torch.randn(1, 6, 12, 16, dtype=torch.float64)
    sources = torch.stack([torch.zeros_like(current), second], 1)
    T2[:, 1] = T2[:, 0]  # both views see the same pixels
    for backend in ("cpp", "reference"):
        cost, count = ops.cost_volume(
            current, sources, K, T2, bins, rules="manydepth", backend=backend
        )
        plain, plain_count = ops.cost_volume(current, sources, K, T2, bins, backend=backend)
        inside = plain_count[0, 0] > 0
        assert (count[0, 0][inside] == 1).all() and (plain_count[0, 0][inside] == 2).all()
        # ManyDepth averages over the one counted view: the second's error.
        torch.testing.assert_close(cost[0, 0][inside], 2 * plain[0, 0][inside] / (1 + 2e-7))


@requires_cpp
@pytest.mark.parametrize("name", ["two_views", "zero_pose_one_of_two"])
def test_cpp_gradients_match_reference(name):
    current, lookups, K, T, bins = make_case(**CASES[name])

    def loss(t, s, backend):
        cost, _ = ops.cost_volume(t, s, K, T, bins, rules="manydepth", backend=backend)
        weight = torch.linspace(-1, 1, cost.numel(), dtype=cost.dtype).reshape(cost.shape)
        return (cost * weight).sum()

    assert_backends_agree_in_gradient(loss, (current, lookups), rtol=1e-10, atol=1e-12)


def test_unknown_rules_are_refused():
    current, lookups, K, T, bins = make_case()
    with pytest.raises(ValueError, match="'rules'"):
        ops.cost_volume(current, lookups, K, T, bins, rules="ManyDepth")
    cost, count = ops.cost_volume(current, lookups, K, T, bins)
    with pytest.raises(ValueError, match="'rules'"):
        ops.postprocess_cost_volume(cost, count, bins, rules="other")


def test_postprocess_manydepth_tie_rule():
    """One valid bin: ManyDepth's argmin over the filled volume returns the
    first bin (a missing bin filled with the same value); ours the valid bin."""
    cost = torch.tensor([0.0, 0.0, 0.5, 0.0]).reshape(1, 4, 1, 1)
    count = (cost > 0).to(torch.int32)
    bins = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert ops.postprocess_cost_volume(cost, count, bins)[2].item() == 3.0
    assert ops.postprocess_cost_volume(cost, count, bins, rules="manydepth")[2].item() == 1.0
