"""Issue 15 in the synthetic subject: the electrodes' random walk and drift checks (fixations on request)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from shared.acquisition import SyntheticSource
from shared.anchors import DriftCheck, plan_drift_checks
from shared.synthetic import SubjectConfig, SyntheticSubject
from shared.synthetic.motion import (
    TRIGGER_DRIFT_CHECK,
    TRIGGER_MOVE,
    TRIGGER_TARGET,
    MinimumJerkPath,
    MotionProfile,
)
from shared.synthetic.noise import RandomWalk
from shared.synthetic.subject import ELECTRODE_WALK_UV_PER_SQRT_S, TRACKER_NOISE_M

# ---- the random walk -------------------------------------------------------------------------


def test_random_walk_in_chunks_equals_one_read_and_starts_at_zero():
    make = lambda: RandomWalk(3, [1.0, 2.0, 0.0], 1000.0, np.random.default_rng(4), knot_s=0.3)  # noqa: E731
    a, b = make(), make()
    whole = a.read(20000)
    parts = [b.read(n) for n in (1, 7, 4000, 992, 299, 14701)]
    np.testing.assert_array_equal(whole, np.concatenate(parts))
    assert np.all(whole[0] == 0.0)
    assert np.all(whole[:, 2] == 0.0) and whole[:, 1].std() > 0  # sigma 0 holds its walk at 0
    # linear between knots: the second difference vanishes except at the knots (every 300 samples)
    kinks = np.flatnonzero(np.abs(np.diff(whole[:, 0], 2)) > 1e-12) + 1
    assert set(kinks) <= set(range(300, 20000, 300))


def test_random_walk_keeps_only_the_knots_of_its_last_read_over_an_hour():
    w = RandomWalk(4, 25.0, 10.0, np.random.default_rng(5))
    held = []
    for _ in range(360):
        w.read(100)  # 10 s at a time, one hour in all
        held.append(len(w._knots))
    assert w.position == 36000 and max(held) <= 12  # the 11 knots of one 10 s read, not 3600


def test_random_walk_increments_have_the_asked_variance():
    sigma, knot = 25.0, 0.5
    w = RandomWalk(200, sigma, 2.0, np.random.default_rng(6), knot_s=knot)  # 200 walks, 2 Hz
    x = w.read(1001)  # 500 s
    inc = np.diff(x[::200], axis=0)  # five independent 100 s increments per walk
    ratio = inc.var() / (100.0 * sigma**2)
    assert 0.88 < ratio < 1.12, ratio  # a sigma off by sqrt(knot_s) would give 0.5 or 2
    with pytest.raises(ValueError, match="sigma"):
        RandomWalk(2, -1.0, 10.0, np.random.default_rng(0))


def test_the_subjects_walk_lies_under_each_electrode_and_changes_no_other_number():
    cfg = dict(seed=11, experiment="I", eeg_rate=500.0)
    seconds = 400.0
    on = SyntheticSubject(SubjectConfig(**cfg))
    off = SyntheticSubject(SubjectConfig(**cfg, electrode_walk_uv_per_sqrt_s=0.0))
    sigma = ELECTRODE_WALK_UV_PER_SQRT_S
    assert on.config.electrode_walk_uv_per_sqrt_s == sigma == 5.0
    a, b = on.record(seconds), off.record(seconds)
    np.testing.assert_array_equal(a.tracker_xyz, b.tracker_xyz)
    np.testing.assert_array_equal(a.emg, b.emg)
    np.testing.assert_array_equal(a.status, b.status)
    walk = a.eeg - b.eeg
    # exactly a random walk from the subject's own "electrode-walk" stream, scaled by the gains
    # (drift lives under the electrode, before its gain): so OU drift, noise ... are unchanged
    ref = RandomWalk(32, sigma * on.session.eeg_gains, 500.0, on.rng("electrode-walk")).read(a.eeg.shape[0])
    np.testing.assert_allclose(walk, ref, rtol=0, atol=1e-6)
    assert np.all(np.abs(walk[0]) < 1e-6)
    inc = np.diff(walk[::50_000], axis=0)  # four 100 s increments on 32 electrodes
    ratio = inc.var() / (100.0 * sigma**2)
    assert 0.6 < ratio < 1.5, ratio  # sigma; half or twice it would give 0.25 or 4


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "25"])
def test_walk_setting_is_validated(bad):
    with pytest.raises(ValueError, match="electrode_walk_uv_per_sqrt_s"):
        SubjectConfig(electrode_walk_uv_per_sqrt_s=bad)


# ---- drift checks ----------------------------------------------------------------------------

CHECKS = tuple(plan_drift_checks(20.0, 6.0, seed=3))  # moves at 6, 12, 18 s


def _dwell(t: np.ndarray, c: DriftCheck) -> np.ndarray:
    return (t >= c.dwell_from_s) & (t <= c.dwell_to_s)


@pytest.mark.parametrize("experiment", ["I", "I*", "II", "III"])
def test_the_subject_fixates_every_drift_check_and_marks_it_in_the_status(experiment):
    s = SyntheticSubject(SubjectConfig(seed=4, experiment=experiment, eeg_rate=2048.0, drift_checks=CHECKS))
    rec = s.record(20.0)
    assert len(CHECKS) == 3 and s.drift_checks == list(CHECKS)
    for c in CHECKS:
        if rec.tracker_xyz is not None:  # the hand (I, I*) or the moved object (II), within tracker noise
            xyz = rec.tracker_xyz[_dwell(rec.tracker_t, c)]
            assert xyz.shape[0] >= 239
            assert np.abs(xyz.mean(axis=0) - c.point).max() < 0.3 * TRACKER_NOISE_M
            assert np.abs(xyz - c.point).max() < 5 * TRACKER_NOISE_M
        else:  # III: the intention and the eyes
            t = rec.intended_t[_dwell(rec.intended_t, c)]
            np.testing.assert_allclose(rec.intended_xyz[_dwell(rec.intended_t, c)], np.tile(c.point, (t.size, 1)),
                                       atol=1e-12)
            np.testing.assert_allclose(s.profile.gaze_path().evaluate(t), np.tile(c.point, (t.size, 1)), atol=1e-12)
        # Status: code 5 for 10 ms from the dwell's first sample
        i = int(round(c.dwell_from_s * 2048.0))
        assert rec.status[i - 1] & 0xFFFF != TRIGGER_DRIFT_CHECK
        assert np.all(rec.status[i:i + 20] & 0xFFFF == TRIGGER_DRIFT_CHECK)
        # and the move towards the point is announced at its start
        j = int(round(c.move_from_s * 2048.0))
        want = TRIGGER_TARGET if experiment == "III" else TRIGGER_MOVE
        assert rec.status[j] & 0xFFFF == want
    codes = [code for _, code in s.profile.events]
    assert codes.count(TRIGGER_DRIFT_CHECK) == 3
    assert np.all(np.diff(s.profile.event_times) >= 0)  # still in time order
    # the experiment carries on between the checks: the target moves again after each dwell
    if rec.tracker_xyz is not None:
        after = (rec.tracker_t > CHECKS[0].dwell_to_s + 1.5) & (rec.tracker_t < CHECKS[1].move_from_s)
        assert np.ptp(rec.tracker_xyz[after], axis=0).max() > 0.03


@pytest.mark.parametrize("experiment", ["I", "III"])
def test_streams_in_chunks_equal_the_batch_with_drift_checks(experiment):
    cfg = SubjectConfig(seed=8, experiment=experiment, eeg_rate=2048.0, drift_checks=CHECKS[:2])
    rec = SyntheticSubject(cfg).record(14.0)
    s = SyntheticSubject(cfg)
    eeg = s.eeg_stream()
    sizes = [1, 100, 5000, 3000, 999, 12000]
    chunks = [eeg.read(n) for n in sizes]
    chunks.append(eeg.read(rec.eeg.shape[0] - sum(sizes)))
    np.testing.assert_allclose(np.concatenate(chunks), rec.eeg, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.concatenate([eeg.status(0, 13000), eeg.status(13000, rec.eeg.shape[0] - 13000)]),
                                  rec.status)
    if experiment == "I":
        trk, emg = s.tracker_stream(), s.emg_stream()
        np.testing.assert_array_equal(np.concatenate([trk.read(1700), trk.read(rec.tracker_xyz.shape[0] - 1700)]),
                                      rec.tracker_xyz)
        np.testing.assert_allclose(np.concatenate([emg.read(6543), emg.read(rec.emg.shape[0] - 6543)]), rec.emg,
                                   atol=1e-9)
    else:
        np.testing.assert_array_equal(s.intended_target(rec.intended_t), rec.intended_xyz)


def test_a_cut_movement_holds_where_it_was_and_the_next_starts_there():
    path = MinimumJerkPath(start=np.zeros(3))
    path.move(1.0, 1.0, np.array([1.0, 0.0, 0.0]))
    path.move(2.5, 1.0, np.array([0.0, 1.0, 0.0]))
    assert path.cut(1.5) and path.n_segments == 1  # the second segment is discarded
    at_cut = path.evaluate(np.array([1.5]))[0]
    np.testing.assert_allclose(at_cut, [0.5, 0.0, 0.0])  # half way, by symmetry of the min-jerk profile
    pos, vel, acc = path.evaluate(np.array([1.4999, 1.5, 2.0, 5.0]), derivatives=True)
    np.testing.assert_allclose(pos[1:], np.tile(at_cut, (3, 1)))
    assert vel[0, 0] > 1.0 and np.all(vel[1:] == 0) and np.all(acc[1:] == 0)
    assert path.end_time == 1.5
    np.testing.assert_allclose(path.last, at_cut)
    path.move(1.5, 0.5, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(path.evaluate(np.array([1.5, 2.0]))[0], at_cut)
    np.testing.assert_allclose(path.evaluate(np.array([2.0]))[0], [0.0, 0.0, 1.0])
    assert not path.cut(3.0)  # nothing in progress at 3 s


@pytest.mark.parametrize("experiment", ["I", "I*", "II"])
def test_a_fixation_in_mid_movement_keeps_velocity_and_acceleration_finite_and_consistent(experiment):
    prof = MotionProfile(experiment, np.random.default_rng(21))
    prof.extend_to(10.0)
    t0, dur = prof.target._t0[3], prof.target._dur[3]
    move = float(t0 + 0.4 * dur)  # the fourth movement is cut at 40 %
    point = np.array([0.4, 0.0, -0.1])
    prof.insert_fixation(point, move, move + 0.8, move + 1.8)
    prof.extend_to(20.0)
    h = 1e-4
    t = np.arange(0.0, 20.0, h)
    pos, vel, acc = prof.target.evaluate(t, derivatives=True)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(acc))
    assert np.abs(np.diff(pos, axis=0)).max() < 5 * h  # no jump: at most 5 m/s
    near_cut = np.abs(t[1:-1] - move) < 2 * h
    dv = (pos[2:] - pos[:-2]) / (2 * h)
    assert np.abs(dv - vel[1:-1])[~near_cut].max() < 1e-3
    da = (vel[2:] - vel[:-2]) / (2 * h)
    assert np.abs(da - acc[1:-1])[~near_cut].max() < 0.5  # acceleration's own kinks are within 2 h
    dwell = (t >= move + 0.8) & (t <= move + 1.8)
    np.testing.assert_allclose(pos[dwell], np.tile(point, (dwell.sum(), 1)), atol=1e-12)
    assert np.all(vel[dwell] == 0)
    assert np.all(np.diff(prof.event_times) >= 0)
    assert prof.target.evaluate(np.array([move + 3.0]))[0].tolist() != point.tolist()  # it moves on


@pytest.mark.parametrize("experiment", ["I", "I*", "II", "III"])
def test_the_path_after_a_fixation_does_not_depend_on_how_far_it_was_drawn(experiment):
    def profile(ahead: float) -> MotionProfile:
        prof = MotionProfile(experiment, np.random.default_rng(30))
        prof.extend_to(ahead)
        prof.insert_fixation((0.4, 0.05, -0.1), 7.3, 8.1, 9.1)
        prof.extend_to(40.0)
        return prof

    a, b = profile(0.0), profile(30.0)  # drawn to 1 s, or 31 s, before the fixation
    t = np.arange(0.0, 40.0, 0.01)
    np.testing.assert_array_equal(a.target.evaluate(t), b.target.evaluate(t))
    np.testing.assert_array_equal(a.gaze_path().evaluate(t), b.gaze_path().evaluate(t))
    assert a.events == b.events
    b.commit(12.0)
    with pytest.raises(ValueError, match="committed"):
        b.insert_fixation((0.4, 0.05, -0.1), 11.0, 11.8, 12.8)


def test_fixations_are_refused_in_the_generated_past_and_with_bad_times():
    s = SyntheticSubject(SubjectConfig(seed=2, experiment="I", eeg_rate=500.0))
    assert s.generated_until_s == 0.0
    eeg = s.eeg_stream()
    eeg.read(500)
    eeg.read(10)  # 1.02 s delivered, read ahead to 1.1 s
    assert s.generated_until_s == pytest.approx(1.098)
    with pytest.raises(ValueError, match=r"moving from 1\.0500 s .* already generated up to 1\.0980 s"):
        s.fixate(DriftCheck((0.4, 0.0, -0.1), 1.05, 1.8, 2.8, 2.1))
    s.emg_stream().read(1100)  # 1.1 s; EMG leads the motion by the electromechanical delay
    assert s.generated_until_s == pytest.approx(1.154)
    del eeg
    with pytest.raises(ValueError, match="already generated up to 1.1540 s"):
        s.fixate(DriftCheck((0.4, 0.0, -0.1), 1.15, 2.0, 3.0, 2.3))
    s.fixate(DriftCheck((0.4, 0.0, -0.1), 1.2, 2.0, 3.0, 2.3))
    with pytest.raises(ValueError, match="before the previous fixation's dwell"):
        s.fixate(DriftCheck((0.4, 0.0, -0.1), 2.5, 3.3, 4.3, 3.6))
    # a batch recording's streams are gone, but what they generated is out: still refused
    r = SyntheticSubject(SubjectConfig(seed=2, experiment="II", eeg_rate=500.0))
    r.record(3.0)
    with pytest.raises(ValueError, match="already generated"):
        r.fixate(DriftCheck((0.4, 0.0, -0.1), 2.0, 2.8, 3.8, 3.1))


@pytest.mark.parametrize("checks, message", [
    ((DriftCheck((0.4, 0.0, -0.1), 2.0, 1.0, 3.0, 1.5),), "0 <= move_from_s < dwell_from_s"),
    ((DriftCheck((0.4, 0.0, -0.1), 1.0, 2.0, 3.0, 3.5),), "anchor_from_s"),
    ((DriftCheck((0.4, float("nan"), -0.1), 1.0, 2.0, 3.0, 2.5),), "point must be 3 finite"),
    ((DriftCheck((0.4, 0.0, -0.1), 1.0, 2.0, 3.0, 2.5), DriftCheck((0.4, 0.0, -0.1), 2.5, 3.0, 4.0, 3.5)),
     "must be in time order and not overlap"),
    (("not a check",), "drift_checks\\[0\\] must be a shared.anchors.DriftCheck"),
])
def test_bad_drift_checks_are_refused_clearly(checks, message):
    with pytest.raises(ValueError, match=message):
        SubjectConfig(drift_checks=checks)


# ---- the live source -------------------------------------------------------------------------


def test_the_acquisition_source_applies_a_check_given_in_500_hz_indices():
    origin = 1_000_000
    src = SyntheticSource(SubjectConfig(seed=6, experiment="I*"), "tracker", duration_s=8.0, index_origin=origin)
    with src:
        blocks = [src.read() for _ in range(48)]  # 1 s of 20 ms blocks
        until = src.subject.generated_until_s
        assert until == pytest.approx(239 / 240.0)
        # asked to move at 0.5 s, already generated: the move starts when nothing is generated yet
        check = src.fixate((0.45, -0.05, -0.05), origin + 250, origin + 1500, origin + 2000)
        assert check is not None and check.move_from_s == until
        assert check.dwell_from_s == 3.0 and check.dwell_to_s == 4.0 and check.anchor_from_s == pytest.approx(3.3)
        assert src.index_at(check.dwell_from_s) == origin + 1500
        # a move squeezed below MIN_MOVE_S gets its dwell postponed
        late = src.fixate((0.35, 0.05, -0.15), origin + 2100, origin + 2101, origin + 2600)
        assert late is not None and late.move_from_s == 4.2
        assert late.dwell_from_s == pytest.approx(4.2 + SyntheticSource.MIN_MOVE_S)
        # a dwell that is already past is not applied
        assert src.fixate((0.4, 0.0, 0.0), origin + 10, origin + 100, origin + 400) is None
        blocks += list(src)
    t = np.concatenate([b.timestamps for b in blocks])
    xyz = np.concatenate([b.data for b in blocks])
    for c in (check, late):
        m = _dwell(t, c)
        assert np.abs(xyz[m] - c.point).max() < 5 * TRACKER_NOISE_M
    with pytest.raises(ValueError, match="move_from < dwell_from < dwell_to"):
        src.fixate((0.4, 0.0, 0.0), origin + 5000, origin + 4000, origin + 6000)
    with pytest.raises(ValueError, match="index_origin"):
        SyntheticSource(index_origin=1.5)


def test_fixations_from_another_thread_land_between_reads_of_every_source_of_the_subject():
    subject = SyntheticSubject(SubjectConfig(seed=9, experiment="I", eeg_rate=500.0))
    sources = {k: SyntheticSource(stream=k, subject=subject, duration_s=40.0) for k in ("tracker", "eeg", "emg")}
    out: dict[str, list] = {k: [] for k in sources}
    for src in sources.values():
        src.open()

    def read(kind: str) -> None:
        out[kind] = list(sources[kind])

    threads = [threading.Thread(target=read, args=(k,)) for k in sources]
    for th in threads:
        th.start()
    tracker = sources["tracker"]
    applied = []
    rng = np.random.default_rng(1)
    for _ in range(40):
        k = tracker.index_at(max(subject.generated_until_s, subject.profile.fixated_until)) + 50
        c = tracker.fixate(rng.uniform((0.3, -0.1, -0.2), (0.45, 0.15, 0.05)), k, k + 400, k + 900)
        if c is not None:
            applied.append(c)
    for th in threads:
        th.join()
    for src in sources.values():
        src.close()
    t = np.concatenate([b.timestamps for b in out["tracker"]])
    xyz = np.concatenate([b.data for b in out["tracker"]])
    assert t.size == 40 * 240
    inside = [c for c in applied if c.dwell_to_s < 40.0]
    assert len(inside) >= 5, len(inside)
    for c in inside:
        assert np.abs(xyz[_dwell(t, c)] - c.point).max() < 5 * TRACKER_NOISE_M
    # the streams read meanwhile equal a batch of a subject given the same checks from the start
    # (the motion after a fixation does not depend on how far ahead it had been drawn)
    ref = SyntheticSubject(SubjectConfig(seed=9, experiment="I", eeg_rate=500.0, drift_checks=tuple(applied)))
    rec = ref.record(40.0)
    np.testing.assert_allclose(np.concatenate([b.data for b in out["eeg"]]), rec.eeg, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.concatenate([b.status for b in out["eeg"]]), rec.status)
    np.testing.assert_allclose(np.concatenate([b.data for b in out["emg"]]), rec.emg, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(xyz, rec.tracker_xyz)


# ---- the command line ------------------------------------------------------------------------


