"""Tests for jaxvox.codesign.structure: validity, hashing, sampling, mutation, crossover, schedule.

Reference numbers: docs/codesign.md §1-§2.
"""

import math

import numpy as np
import pytest

from jaxvox.codesign import structure as S


def grid(*rows: str) -> np.ndarray:
    """Build a body from row strings of digits, e.g. grid("00300", ...)."""
    return np.array([[int(ch) for ch in row] for row in rows], dtype=np.int64)


# A valid 5x5 walker-like body used throughout.
VALID = grid(
    "00000",
    "11311",
    "12021",
    "14041",
    "10001",
)


# --------------------------------------------------------------------------- constants


def test_voxel_codes_and_weights():
    assert (S.EMPTY, S.RIGID, S.SOFT, S.H_ACT, S.V_ACT) == (0, 1, 2, 3, 4)
    assert S.VOXEL_WEIGHTS == (0.6, 0.2, 0.2, 0.2, 0.2)
    np.testing.assert_allclose(S.VOXEL_PROBS, [3 / 7, 1 / 7, 1 / 7, 1 / 7, 1 / 7])


# --------------------------------------------------------------------------- validity


def test_valid_body_passes_and_is_copied_as_int64():
    out = S.validate_body(VALID.astype(float))
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, VALID)
    out[0, 0] = 4
    assert VALID[0, 0] == 0  # returned a copy
    assert S.is_valid(VALID)
    assert S.is_connected(VALID)
    assert S.has_actuator(VALID)


def test_single_actuator_voxel_is_valid():
    body = np.zeros((5, 5), dtype=int)
    body[2, 3] = S.V_ACT
    assert S.is_valid(body)
    assert S.count_components(body) == 1


def test_diagonal_only_contact_is_disconnected():
    body = grid(
        "30000",
        "03000",
        "00000",
        "00000",
        "00000",
    )
    assert S.count_components(body) == 2
    assert not S.is_connected(body)
    assert not S.is_valid(body)
    with pytest.raises(ValueError, match=r"not 4-connected.*2 separate pieces"):
        S.validate_body(body)


def test_disconnected_pieces_are_counted():
    body = grid(
        "33000",
        "00000",
        "00110",
        "00000",
        "20002",
    )
    assert S.count_components(body) == 4
    with pytest.raises(ValueError, match=r"4 separate pieces"):
        S.validate_body(body)


def test_u_shape_is_connected():
    # Connectivity runs around the bend; a naive row/column check would split it.
    body = grid(
        "10001",
        "10001",
        "10001",
        "10001",
        "11311",
    )
    assert S.is_connected(body)
    assert S.is_valid(body)


def test_no_actuator():
    body = grid(
        "11111",
        "12221",
        "00000",
        "00000",
        "00000",
    )
    assert S.is_connected(body)
    assert not S.has_actuator(body)
    with pytest.raises(ValueError, match="no actuator"):
        S.validate_body(body)


def test_all_empty_body():
    body = np.zeros((5, 5), dtype=int)
    assert S.count_components(body) == 0
    assert not S.is_connected(body)
    with pytest.raises(ValueError, match="no voxels"):
        S.validate_body(body)


@pytest.mark.parametrize("bad", [5, -1, 1.5, np.nan])
def test_bad_codes(bad):
    body = VALID.astype(float)
    body[0, 0] = bad
    with pytest.raises(ValueError, match=r"codes outside 0\.\.4"):
        S.validate_body(body)
    assert not S.is_valid(body)


@pytest.mark.parametrize("shape", [(25,), (1, 5, 5), ()])
def test_wrong_ndim(shape):
    body = np.full(shape, S.H_ACT)
    with pytest.raises(ValueError, match=r"must be a 2-D matrix.*%d-D" % len(shape)):
        S.validate_body(body)
    assert not S.is_valid(body)


def test_zero_size_and_non_numeric():
    with pytest.raises(ValueError, match="empty"):
        S.validate_body(np.zeros((0, 5)))
    with pytest.raises(ValueError, match="numeric"):
        S.validate_body(np.array([["3"]]))


def test_error_messages_are_distinct():
    cases = [
        np.zeros(25),  # not 2-D
        np.zeros((0, 5)),  # zero cells
        np.full((5, 5), 7),  # bad codes
        np.zeros((5, 5)),  # no voxels
        grid("30000", "03000", "00000", "00000", "00000"),  # disconnected
        grid("11111", "00000", "00000", "00000", "00000"),  # no actuator
    ]
    messages = []
    for body in cases:
        with pytest.raises(ValueError) as info:
            S.validate_body(body)
        messages.append(str(info.value).split(":")[0])
    assert len(set(messages)) == len(cases), messages


# --------------------------------------------------------------------------- hashing


def test_body_hash_is_row_major_codes():
    assert S.body_hash(VALID) == "00000" "11311" "12021" "14041" "10001"
    assert S.body_hash(VALID.astype(float)) == S.body_hash(VALID)
    assert S.body_hash(VALID.T) != S.body_hash(VALID)
    assert len(S.body_hash(VALID)) == 25


def test_body_hash_roundtrip_and_errors():
    back = S.body_from_hash(S.body_hash(VALID))
    np.testing.assert_array_equal(back, VALID)
    assert back.dtype == np.int64
    with pytest.raises(ValueError):
        S.body_from_hash("0123")
    with pytest.raises(ValueError):
        S.body_from_hash("5" * 25)
    with pytest.raises(ValueError, match="outside"):
        S.body_hash(np.full((5, 5), 9))


# --------------------------------------------------------------------------- sampling


def test_raw_voxel_draw_marginals():
    rng = np.random.default_rng(0)
    cells = S.draw_voxels(rng, (8000, 25)).ravel()  # 200k i.i.d. cells
    freq = np.bincount(cells, minlength=5) / cells.size
    assert abs(freq[0] - 3 / 7) < 0.007
    for t in range(1, 5):
        assert abs(freq[t] - 1 / 7) < 0.006


def test_sample_body_valid_and_marginals():
    rng = np.random.default_rng(1)
    bodies = np.stack([S.sample_body(rng) for _ in range(1500)])
    assert bodies.shape == (1500, 5, 5)
    assert bodies.dtype == np.int64
    assert all(S.is_valid(b) for b in bodies)
    freq = np.bincount(bodies.ravel(), minlength=5) / bodies.size
    # Conditioning on validity removes empty-heavy matrices: empty falls below 3/7 and
    # each filled type rises above 1/7, but the four filled types stay near each other.
    assert 0.28 < freq[0] < 3 / 7
    for t in range(1, 5):
        assert 1 / 7 < freq[t] < 0.19
    assert freq[1:].max() - freq[1:].min() < 0.015
    # Many distinct bodies, not a handful repeated.
    assert len({S.body_hash(b) for b in bodies}) > 1450


def test_sample_body_deterministic_from_seed():
    a = [S.sample_body(np.random.default_rng(42)) for _ in range(2)]
    np.testing.assert_array_equal(a[0], a[1])
    r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(20):
        np.testing.assert_array_equal(S.sample_body(r1), S.sample_body(r2))
    b = S.sample_body(np.random.default_rng(43))
    assert S.body_hash(b) != S.body_hash(a[0])


def test_sample_body_skips_seen_and_other_shapes():
    first = S.sample_body(np.random.default_rng(3))
    seen = {S.body_hash(first)}
    again = S.sample_body(np.random.default_rng(3), seen=seen)
    assert S.body_hash(again) not in seen
    assert seen == {S.body_hash(first)}  # not modified
    tall = S.sample_body(np.random.default_rng(0), shape=(7, 3))
    assert tall.shape == (7, 3) and S.is_valid(tall)
    with pytest.raises(ValueError):
        S.sample_body(np.random.default_rng(0), shape=(0, 5))


# --------------------------------------------------------------------------- mutation


class ScriptedRng:
    """Stands in for numpy's Generator: returns scripted uniforms and voxel draws."""

    def __init__(self, uniforms, codes):
        self.uniforms = list(uniforms)
        self.codes = list(codes)

    def random(self, shape):
        out = self.uniforms.pop(0)
        assert out.shape == shape
        return out

    def choice(self, n, size, p):
        out = self.codes.pop(0)
        assert out.shape == size and n == 5
        return out


def _mask(cells, shape=(5, 5)):
    u = np.full(shape, 0.99)
    for rc in cells:
        u[rc] = 0.0
    return u


def _codes(values, shape=(5, 5)):
    c = np.zeros(shape, dtype=np.int64)
    for rc, v in values.items():
        c[rc] = v
    return c


def test_mutate_restarts_from_parent_each_attempt():
    parent = grid(
        "00000",
        "00000",
        "11311",
        "00000",
        "00000",
    )
    first_try = parent.copy()
    first_try[1, 0] = S.RIGID  # valid, but marked as already seen
    seen = {S.body_hash(parent), S.body_hash(first_try)}
    rng = ScriptedRng(
        uniforms=[_mask([(1, 0)]), _mask([(3, 4)])],
        codes=[_codes({(1, 0): S.RIGID}), _codes({(3, 4): S.SOFT})],
    )
    child = S.mutate(rng, parent, seen)
    expected = parent.copy()
    expected[3, 4] = S.SOFT  # the (1, 0) change of the rejected try is gone
    np.testing.assert_array_equal(child, expected)


def test_mutate_redraw_may_repeat_code_and_rejects_parent_copy():
    parent = grid("00000", "00000", "11311", "00000", "00000")
    # Attempt 1 redraws (2,2) but gets the same code back: equals parent -> rejected.
    # Attempt 2 redraws (2,0) to EMPTY: still connected, has actuator -> accepted.
    rng = ScriptedRng(
        uniforms=[_mask([(2, 2)]), _mask([(2, 0)])],
        codes=[_codes({(2, 2): S.H_ACT}), _codes({(2, 0): S.EMPTY})],
    )
    child = S.mutate(rng, parent, seen={S.body_hash(parent)})
    np.testing.assert_array_equal(child, grid("00000", "00000", "01311", "00000", "00000"))


def test_mutate_rejects_invalid_children():
    parent = grid("00000", "00000", "11311", "00000", "00000")
    # Attempt 1 removes the only actuator; attempt 2 splits the body; attempt 3 is fine.
    rng = ScriptedRng(
        uniforms=[_mask([(2, 2)]), _mask([(2, 1)]), _mask([(0, 0)])],
        codes=[
            _codes({(2, 2): S.RIGID}),
            _codes({(2, 1): S.EMPTY}),
            _codes({(0, 0): S.EMPTY}),  # a redraw to the same EMPTY: equals parent
        ],
    )
    assert S.mutate(rng, parent, seen=set(), max_attempts=3) is None
    assert rng.uniforms == [] and rng.codes == []  # exactly 3 attempts were made


def test_mutate_never_returns_seen_or_parent():
    rng = np.random.default_rng(5)
    parent = S.validate_body(VALID)
    seen = {S.body_hash(parent)}
    changed = []
    for _ in range(300):
        child = S.mutate(rng, parent, seen)
        assert child is not None
        h = S.body_hash(child)
        assert h not in seen
        assert not np.array_equal(child, parent)
        assert S.is_valid(child)
        seen.add(h)
        changed.append(int((child != parent).sum()))
    assert len(seen) == 301
    # rate 0.1 over 25 cells: about 2 effective changes per accepted child.
    assert 1.0 <= np.mean(changed) <= 4.0
    np.testing.assert_array_equal(parent, VALID)  # parent untouched


def test_mutate_gives_up():
    rng = np.random.default_rng(0)
    assert S.mutate(rng, VALID, seen=set(), rate=0.0) is None  # child == parent always
    assert S.mutate(rng, VALID, seen=set(), max_attempts=0) is None
    with pytest.raises(ValueError, match="rate"):
        S.mutate(rng, VALID, seen=set(), rate=1.5)
    with pytest.raises(ValueError, match="no actuator"):
        S.mutate(rng, grid("11111", "00000", "00000", "00000", "00000"), seen=set())


def test_mutate_deterministic_from_seed():
    seen = {S.body_hash(VALID)}
    a = S.mutate(np.random.default_rng(11), VALID, seen)
    b = S.mutate(np.random.default_rng(11), VALID, seen)
    np.testing.assert_array_equal(a, b)
    others = {S.body_hash(S.mutate(np.random.default_rng(s), VALID, seen)) for s in range(12, 22)}
    assert len(others) > 5


# --------------------------------------------------------------------------- crossover

ONES = np.full((5, 5), 1)
TWOS = np.full((5, 5), 2)

# Hand-written children of crossover_at(ONES, TWOS, axis, mid): parent 1 gives "1".
EXPECTED_CUTS = {
    (0, 1): ("11111", "22222", "22222", "22222", "22222"),
    (0, 2): ("11111", "11111", "22222", "22222", "22222"),
    (0, 3): ("11111", "11111", "11111", "22222", "22222"),
    (0, 4): ("11111", "11111", "11111", "11111", "22222"),
    (1, 1): ("12222", "12222", "12222", "12222", "12222"),
    (1, 2): ("11222", "11222", "11222", "11222", "11222"),
    (1, 3): ("11122", "11122", "11122", "11122", "11122"),
    (1, 4): ("11112", "11112", "11112", "11112", "11112"),
}


@pytest.mark.parametrize("axis,mid", sorted(EXPECTED_CUTS))
def test_crossover_at_each_cut_line(axis, mid):
    child = S.crossover_at(ONES, TWOS, axis, mid)
    np.testing.assert_array_equal(child, grid(*EXPECTED_CUTS[axis, mid]))
    # Same cut on two random parents: exact rows (axis 0) or columns (axis 1).
    rng = np.random.default_rng(100 * axis + mid)
    p1, p2 = S.draw_voxels(rng, (5, 5)), S.draw_voxels(rng, (5, 5))
    c = S.crossover_at(p1, p2, axis, mid)
    for k in range(5):
        src = p1 if k < mid else p2
        if axis == 0:
            np.testing.assert_array_equal(c[k, :], src[k, :])
        else:
            np.testing.assert_array_equal(c[:, k], src[:, k])
    assert S.recover_cut(ONES, TWOS, child) == (axis, mid)


def test_crossover_at_rejects_bad_cuts():
    for axis, mid in [(0, 0), (0, 5), (1, 0), (1, 5), (2, 2), (-1, 2)]:
        with pytest.raises(ValueError):
            S.crossover_at(ONES, TWOS, axis, mid)
    with pytest.raises(ValueError, match="shape"):
        S.crossover_at(ONES, np.ones((5, 4)), 0, 2)


def test_recover_cut_prefers_horizontal_and_reports_none():
    # Parents equal everywhere: every cut reproduces the child; horizontal mid=1 first.
    assert S.recover_cut(VALID, VALID, VALID) == (0, 1)
    assert S.recover_cut(ONES, TWOS, np.full((5, 5), 3)) is None


def test_crossover_draws_all_eight_cuts_uniformly():
    p1, p2 = np.full((5, 5), S.H_ACT), np.full((5, 5), S.V_ACT)
    seen = {S.body_hash(p1), S.body_hash(p2)}
    rng = np.random.default_rng(0)
    counts = {}
    for _ in range(1600):
        out = S.crossover(rng, p1, p2, seen)
        assert out is not None
        child, axis, mid = out
        np.testing.assert_array_equal(child, S.crossover_at(p1, p2, axis, mid))
        counts[axis, mid] = counts.get((axis, mid), 0) + 1
    assert set(counts) == set(EXPECTED_CUTS)
    assert all(140 <= n <= 260 for n in counts.values()), counts


def test_crossover_redraws_invalid_cuts():
    # Every horizontal cut drops both parents' actuator rows -> invalid; vertical cuts keep
    # p1's bottom-row actuators -> valid. So every returned cut must be vertical.
    p1 = grid("11111", "11111", "11111", "11111", "33333")
    p2 = grid("44444", "11111", "11111", "11111", "11111")
    seen = {S.body_hash(p1), S.body_hash(p2)}
    rng = np.random.default_rng(1)
    results = [S.crossover(rng, p1, p2, seen) for _ in range(200)]
    assert all(r is not None and r[1] == 1 for r in results)
    assert {r[2] for r in results} == {1, 2, 3, 4}
    # With a single try, a horizontal draw cannot be redrawn: about half give None.
    single = [S.crossover(rng, p1, p2, seen, max_cuts=1) for _ in range(400)]
    n_none = sum(r is None for r in single)
    assert 140 <= n_none <= 260


def test_crossover_no_valid_cut_returns_none():
    # p1's only actuator is at (4,4), p2's at (0,0): no straight cut keeps either.
    p1 = np.ones((5, 5), dtype=int)
    p1[4, 4] = S.H_ACT
    p2 = np.ones((5, 5), dtype=int)
    p2[0, 0] = S.V_ACT
    rng = np.random.default_rng(2)
    assert all(S.crossover(rng, p1, p2, seen=set()) is None for _ in range(20))


def test_crossover_duplicate_returns_none():
    p1, p2 = np.full((5, 5), S.H_ACT), np.full((5, 5), S.V_ACT)
    all_children = {S.body_hash(S.crossover_at(p1, p2, a, m)) for a, m in EXPECTED_CUTS}
    rng = np.random.default_rng(3)
    assert all(S.crossover(rng, p1, p2, all_children) is None for _ in range(50))
    # One child blocked: it is never returned; the others still are.
    blocked = S.body_hash(S.crossover_at(p1, p2, 0, 2))
    outs = [S.crossover(rng, p1, p2, {blocked}) for _ in range(200)]
    got = [o for o in outs if o is not None]
    assert got and all(S.body_hash(o[0]) != blocked for o in got)
    assert any(o is None for o in outs)


def test_crossover_child_equal_to_parent_is_rejected_via_seen():
    # Parents share rows 2..4, so the cut (0, 2) gives back parent 2 exactly.
    p1 = grid("33333", "33333", "11111", "11111", "11111")
    p2 = grid("44444", "44444", "11111", "11111", "11111")
    seen = {S.body_hash(p1), S.body_hash(p2)}
    rng = np.random.default_rng(4)
    for _ in range(200):
        out = S.crossover(rng, p1, p2, seen)
        if out is not None:
            assert S.body_hash(out[0]) not in seen


def test_crossover_deterministic_from_seed():
    p1, p2 = np.full((5, 5), S.H_ACT), np.full((5, 5), S.V_ACT)

    def run(seed):
        rng = np.random.default_rng(seed)
        return [S.crossover(rng, p1, p2, set())[1:] for _ in range(10)]

    assert run(9) == run(9)
    assert run(9) != run(10)


# --------------------------------------------------------------------------- survivors


def _simulate(budget, population, lo, hi=0.6, stop_after_budget=False):
    """The GA loop's bookkeeping: survivors per generation and cumulative trained.

    stop_after_budget=False: old repo, stops the moment n == B.
    stop_after_budget=True: new repo, checks n > B before each slot (trains B + 1).
    """
    n = population  # generation 0 trains everyone
    survivors, trained, cumulative = [], [], [n]
    while (n <= budget) if stop_after_budget else (n < budget):
        s = S.survivor_count(n, budget, population, rate_high=hi, rate_low=lo)
        survivors.append(s)
        t = 0
        for _slot in range(population - s):  # children, trained one by one
            if (n > budget) if stop_after_budget else (n == budget):
                break
            n += 1
            t += 1
        trained.append(t)
        cumulative.append(n)
    return survivors, trained, cumulative


def test_survivor_schedule_lamarck_defaults():
    survivors, trained, cumulative = _simulate(250, 25, lo=0.1)
    assert survivors == [14, 14, 13, 13, 12, 11, 11, 10, 9, 8, 7, 7, 6, 5, 4]
    assert trained == [11, 11, 12, 12, 13, 14, 14, 15, 16, 17, 18, 18, 19, 20, 15]
    assert cumulative == [25, 36, 47, 59, 71, 84, 98, 112, 127, 143, 160, 178, 196, 215, 235, 250]
    # New repo's off-by-one stop: same survivors, last generation trains 16 -> 251.
    s_new, t_new, c_new = _simulate(250, 25, lo=0.1, stop_after_budget=True)
    assert s_new == survivors
    assert t_new[-1] == 16 and c_new[-1] == 251


def test_survivor_schedule_evogym():
    survivors, _, cumulative = _simulate(250, 25, lo=0.0)
    assert survivors == [14, 13, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2]
    assert cumulative == [25, 36, 48, 60, 73, 87, 102, 118, 135, 153, 172, 192, 213, 235, 250]


@pytest.mark.parametrize("lo", [0.1, 0.0])
def test_generation_schedule_matches_simulation(lo):
    survivors, _, cumulative = _simulate(250, 25, lo=lo)
    sched = S.generation_schedule(250, 25, rate_high=0.6, rate_low=lo)
    assert sched.survivors == survivors
    assert sched.cumulative == cumulative
    assert sched.children == [25 - s for s in survivors]
    assert sched.cumulative[-1] == 250


def test_survivor_count_exact_ceil():
    # rate = 0.1 + 0.5 * 18/50 = 0.28 exactly, 0.28 * 25 = 7: survivors must be 7.
    assert S.survivor_count(32, 51, 25, rate_high=0.6, rate_low=0.1) == 7
    # Naive float arithmetic lands just above 7 and ceils to 8 (the off-by-one avoided).
    naive = math.ceil((0.1 + (0.6 - 0.1) * (51 - 32 - 1) / (51 - 1)) * 25)
    assert naive == 8
    # 0.6 * 7/35 * 25 = 3 exactly.
    assert S.survivor_count(28, 36, 25, rate_high=0.6, rate_low=0.0) == 3


def test_survivor_count_bounds():
    assert S.survivor_count(249, 250, 25) == 2  # rate 0 -> floor of 2
    assert S.survivor_count(400, 250, 25) == 2  # past the budget, still 2
    assert S.survivor_count(0, 250, 25, rate_high=1.0) == 25  # capped at P
    assert S.survivor_count(25, 250, 25) == 14
    with pytest.raises(ValueError):
        S.survivor_count(0, 1, 25)
    with pytest.raises(ValueError, match="no room"):
        S.generation_schedule(10, 2)
