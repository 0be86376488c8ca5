"""Crowded marks and the hold of tracking.marks.MarkTracker (issue 16): marks about to merge are left
out of the frame, a mark left out stays out hold_frames frames, marks crowded in the start image are
set aside for good; the marks are still tracked meanwhile (never a swap)."""

import numpy as np
import pytest

from servocell.tracking.marks import MarkTracker, crowded

AREA = np.pi * 5.0 ** 2  # discs of radius 5 px


def test_crowded_is_the_gap_between_the_discs():
    p = np.array([[0.0, 0.0], [15.0, 0.0], [100.0, 0.0], [np.nan, np.nan]])
    a = np.full(4, AREA)
    assert crowded(p, a, 6.0).tolist() == [True, True, False, False]  # gap 5 px < 6
    assert crowded(p, a, 4.0).tolist() == [False, False, False, False]  # gap 5 px >= 4
    assert crowded(p, [AREA, 4 * AREA, AREA, AREA], 4.0).tolist() == [True, True, False, False]  # r = 10: gap 0
    assert not crowded(p[:1], a[:1], 6.0).any()


def _square():
    return np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0], [150.0, 300.0]])


def test_a_crowded_mark_is_held_out_then_handed_back():
    desired = _square()
    tr = MarkTracker(desired, crowd_margin_px=6.0, hold_frames=5)
    tr.start_at(desired, np.full(5, AREA))
    assert not tr.set_aside.any()
    pos = desired.copy()
    pos[1] = [108.0, 100.0] + np.array([6.0, 0.0])  # mark 1 moved next to mark 0 (gap 4 px)
    tr.last_known[1] = pos[1]
    tr.points[1] = pos[1]
    st = tr.update(pos, np.full(5, AREA))
    assert sorted(st.crowded) == [0, 1] and not st.tracked[0] and not st.tracked[1]
    assert np.isnan(st.points[[0, 1]]).all() and np.allclose(st.points[2:], desired[2:])
    # apart again: still held for 5 frames (not one frame in, one out), tracked all along
    pos[1] = desired[1]
    for k in range(5):
        tr.points[1] = pos[1]  # (a jump no tracker would follow: put it where it is)
        st = tr.update(pos, np.full(5, AREA))
        assert st.held == [0, 1] and np.isnan(st.points[[0, 1]]).all(), k
        assert np.allclose(tr.points[0], desired[0])  # the tracker still follows it
    st = tr.update(pos, np.full(5, AREA))
    assert st.tracked.all() and np.allclose(st.points, desired)


def test_a_lost_mark_is_held_after_it_is_found_again():
    desired = _square()
    tr = MarkTracker(desired, hold_frames=3)
    tr.start_at(desired)
    st = tr.update(desired[[0, 1, 3, 4]])
    assert st.lost == [2]
    seen = [tr.update(desired).tracked[2] for _ in range(4)]
    assert seen == [False, False, False, True]


def test_marks_crowded_at_the_start_are_set_aside_for_good():
    desired = _square()
    desired[4] = [111.0, 110.0]  # next to mark 0
    tr = MarkTracker(desired, crowd_margin_px=6.0, hold_frames=2)
    tr.start_at(desired, np.full(5, AREA))
    assert tr.set_aside.tolist() == [True, False, False, False, True]
    far = desired.copy()
    far[4] = [150.0, 300.0]
    tr.points[4] = far[4]
    for _ in range(10):
        st = tr.update(far, np.full(5, AREA))
    assert not st.tracked[0] and not st.tracked[4] and st.tracked[1:4].all()
    assert np.allclose(tr.points[4], far[4])  # tracked, never handed out


def test_without_the_options_nothing_changes():
    desired = _square()
    tr = MarkTracker(desired)
    tr.start_at(desired, np.full(5, AREA))  # areas ignored without crowd_margin_px
    close = desired.copy()
    close[1] = [112.0, 100.0]
    tr.points[1] = close[1]
    st = tr.update(close, np.full(5, AREA))
    assert st.tracked.all() and st.crowded == [] and st.held == []


@pytest.mark.parametrize("kw", [{"crowd_margin_px": -1.0}, {"crowd_margin_px": float("nan")}, {"hold_frames": -1},
                                {"hold_frames": 2.5}])
def test_bad_options_are_refused_by_name(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        MarkTracker(_square(), **kw)


def test_crowded_marks_are_handed_back_rather_than_leave_too_few():
    desired = _square()
    desired[4] = [111.0, 110.0]  # next to mark 0 (gap 4.9 px)
    desired[2] = [200.0, 113.0]  # near mark 1 (gap 3 px): the more crowded pair
    areas = np.full(5, AREA)
    tr = MarkTracker(desired, crowd_margin_px=6.0, keep_at_least=3)
    tr.start_at(desired, areas)
    assert tr.set_aside.tolist() == [False, True, True, False, False]  # the two most crowded only
    tr = MarkTracker(desired, crowd_margin_px=6.0, hold_frames=10, keep_at_least=4)
    tr.start_at(desired, np.full(5, AREA))
    assert tr.set_aside.sum() == 1
    st = tr.update(desired, areas)
    # three of the four left out handed back: not the set-aside one, the least crowded first
    assert st.tracked.sum() == 4
    assert st.tracked[3] and st.tracked[0] and st.tracked[4]
