"""pbem.output.metrics: dissociation events read off l_st(t) (Fig. 3b), on series with known answers."""

import numpy as np
import pytest

from pbem.output.metrics import dissociation_summary, dissociations


def zigzag():
    """l_st: ramp to 60 (t = 60), break-off to 5 over 3 rows, regrow to 50, fall to 30, regrow
    with a 5a wiggle (too small to count), last fall to 2 still under way at the end."""
    pieces = [np.linspace(0, 60, 61), [40.0, 20.0, 5.0], np.linspace(5, 50, 46)[1:],
              [40.0, 30.0], np.linspace(30, 55, 26)[1:], [50.0], np.linspace(51, 70, 20),
              [50.0, 10.0, 2.0]]
    y = np.concatenate(pieces)
    return np.arange(len(y), dtype=float), y


def test_events_of_a_known_zigzag():
    t, y = zigzag()
    shed = np.cumsum(np.r_[0, np.diff(y) < -5])  # one "shed cell" per fall of a row by > 5a
    n = np.round(y).astype(int)
    ev = dissociations(t, y, n, shed)
    assert [(e.t_peak, e.l_peak, e.t_fall, e.t_low, e.l_low) for e in ev] == [
        (60.0, 60.0, 60.0, 63.0, 5.0), (108.0, 50.0, 108.0, 110.0, 30.0),
        (156.0, 70.0, 156.0, 159.0, 2.0)]
    assert [e.shed for e in ev] == [3, 2, 3] and ev[0].n_peak == 60 and ev[0].n_low == 5
    s = dissociation_summary({"t": t, "streamer_length": y})
    assert s["count"] == 3 and s["mean_interval"] == pytest.approx((156.0 - 60.0) / 2)


def test_a_flat_top_is_not_part_of_the_fall():
    """l_st held at the outlet (a plateau) then one-row break-off: the fall starts at the
    plateau's last row, not its first (the peak), so Fig. 3b's band is the fall itself."""
    t = np.arange(50.0)
    y = np.r_[np.linspace(0, 90, 11), np.full(29, 90.0), [50.0, 8.0], np.linspace(8, 40, 8)]
    (e,) = dissociations(t, y)
    assert (e.t_peak, e.t_fall, e.t_low, e.l_low) == (10.0, 39.0, 41.0, 8.0)


def test_a_fall_in_two_steps_is_dated_by_its_first():
    """28a -> 11.5a (crosses the 18.2a threshold), a slight rise for 8 rows, -> 2.9a: the
    break-off is the first step (as in the paper run at t* = 332-342)."""
    t = np.arange(30.0)
    y = np.r_[np.linspace(0, 28, 11), np.linspace(11.5, 11.6, 9), [2.9], np.linspace(3, 30, 9)]
    (e,) = dissociations(t, y)
    assert (e.t_peak, e.t_fall, e.t_low, e.l_low) == (10.0, 10.0, 20.0, 2.9)


def test_noise_below_the_thresholds_is_not_an_event():
    """A noisy ramp (noise < the 10a drop; falls < 30 % of the level) has no event."""
    rng = np.random.default_rng(2)
    t = np.arange(400.0)
    y = 0.2 * t + rng.uniform(-4.0, 4.0, len(t))
    assert dissociations(t, y) == []
    y2 = y.copy()
    y2[300:] -= 30.0  # the same ramp with one sudden 30a break-off at t = 300
    (e,) = dissociations(t, y2)
    # the noisy ramp's highest point before the drop, lowest after it: within 8a / 0.2 = 40 rows
    assert 260 <= e.t_peak <= 299 and e.t_peak <= e.t_fall <= 299 and 300 <= e.t_low <= 340


@pytest.mark.parametrize("drop, fraction, n", [(10.0, 0.3, 3), (21.0, 0.0, 2), (56.0, 0.0, 1),
                                               (10.0, 0.95, 1)])
def test_thresholds_decide_which_falls_count(drop, fraction, n):
    """Falls of the zigzag: 55a, 20a and 68a; from peaks 60, 50, 70."""
    t, y = zigzag()
    assert len(dissociations(t, y, drop=drop, fraction=fraction)) == n


def test_bad_series():
    assert dissociations([], []) == []
    with pytest.raises(ValueError):
        dissociations([0.0, 1.0], [0.0])
