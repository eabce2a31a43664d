"""How a collision is said: the pair, where, and the depth in words a person can act on."""

from __future__ import annotations

from layla_planner.collision import CollisionReport, gap_text


def test_a_penetration_under_a_tenth_of_a_millimetre_is_not_said_as_zero():
    assert gap_text(-0.0123) == "penetration 12.3 mm"
    assert gap_text(-3e-5) == "penetration 0.03 mm"  # was "penetration 0.0 mm"
    assert gap_text(-1.2e-6) == "penetration 0.0012 mm"
    assert gap_text(0.004) == "4.0 mm apart, under the margin"  # a positive distance is no penetration
    assert gap_text(0.0) == "0 mm apart, under the margin"


def test_a_report_names_the_pair_the_sample_and_the_depth():
    rep = CollisionReport(ok=False, index=3, pair=("head", "obstacle 'creel'"), distance=-4e-5, closest_index=3)
    assert rep.describe(t=[0.0, 0.004, 0.008, 0.012], s=[0.0, 0.001, 0.002, 0.0035]) == (
        "head collides with obstacle 'creel' at sample 3 (t = 0.012 s, arc length 3.5 mm): penetration 0.04 mm"
    )
    ok = CollisionReport(ok=True, index=None, pair=("forearm", "table"), distance=0.0412, closest_index=1)
    assert ok.describe() == "closest forearm–table 41.2 mm at sample 1"
