import math
import pickle

import pytest

from lexalm import schedules as S


def test_values():
    assert S.Constant(15)(7) == 15.0
    assert S.Harmonic(5)(0) == 5.0 and S.Harmonic(5)(4) == 1.0
    assert S.Polynomial(15, 2)(2) == 135.0
    assert math.isclose(S.Geometric(1.0, 2.0)(10), 1024.0)
    assert S.Geometric(1.0, 2.0, cap=100.0)(10) == 100.0
    assert S.Geometric(1.0, 2.0)(5000) == math.inf  # no OverflowError
    assert math.isclose(S.Geometric(1.0, 0.5, cap=0.1)(10), 0.1)


def test_schedules_pickle():
    for s in (S.Constant(1.0), S.Harmonic(5.0), S.Polynomial(15.0, 1), S.Geometric(1.0, 2.0, 1e4)):
        assert pickle.loads(pickle.dumps(s)) == s


def test_default_schedules_follow_the_paper_at_any_number_of_levels():
    (one,) = S.default_schedules(1)
    assert one(0) == one(100) == 15.0
    high, low = S.default_schedules(2)
    assert [high(i) for i in range(3)] == [15.0, 60.0, 135.0] and [low(i) for i in range(3)] == [5.0, 2.5, 5 / 3]
    sch = S.default_schedules(4)
    for i in (0, 9, 99):
        assert [s(i) for s in sch] == [15 * (i + 1) ** 6, 15 * (i + 1) ** 4, 15 * (i + 1) ** 2, 5 / (i + 1)]
    assert S.check_hierarchy([[("a", s)] for s in sch]) == []


def test_penalty_at_rejects_bad_values():
    with pytest.raises(ValueError, match=r"block 'x'.*-1.*i=3"):
        S.penalty_at(lambda i: -1.0, 3, "x")
    with pytest.raises(ValueError, match="positive and finite"):
        S.penalty_at(lambda i: float("nan"), 0, "x")


def test_check_hierarchy_flags_what_theory_forbids():
    summable = S.check_hierarchy([[("a", S.Constant(15))], [("b", lambda i: 10 / (i + 1) ** 2)]])
    assert any("bounded" in m and "'b'" in m for m in summable)
    capped = S.check_hierarchy([[("a", S.Geometric(1.0, 1.5, cap=1e4))], [("b", S.Constant(5))]])
    assert any("not falling" in m for m in capped)
    equal = S.check_hierarchy([[("a", S.Constant(15))], [("b", S.Constant(15))]])
    assert any("not falling" in m for m in equal)
    slow = S.check_hierarchy([[("a", lambda i: 15 * math.log(i + 2))], [("b", S.Constant(5))]])
    assert slow == []


def test_renamed_functions_keep_their_old_names_with_a_warning():
    """schedules.evaluate, functional.displacement and distributed.resolve were renamed (penalty_at,
    penalized_displacement, sync_for); the old names still work and say so."""
    import torch

    from lexalm import cones
    from lexalm import distributed as D
    from lexalm import functional as F

    with pytest.warns(DeprecationWarning, match="penalty_at"):
        assert S.evaluate(S.Harmonic(5.0), 4, "a") == S.penalty_at(S.Harmonic(5.0), 4, "a") == 1.0
    c, lam = torch.tensor([1.0]), torch.tensor([-2.0])
    with pytest.warns(DeprecationWarning, match="penalized_displacement"):
        old = F.displacement(c, lam, 2.0, cones.Nonpositive())
    assert torch.equal(old, F.penalized_displacement(c, lam, 2.0, cones.Nonpositive()))
    with pytest.warns(DeprecationWarning, match="sync_for"):
        assert D.resolve(None) is None
