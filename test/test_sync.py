"""Tests of ros2_projfusion.sync.FrameSynchronizer with delayed, shuffled, lossy streams."""
from __future__ import annotations

import random
import threading

import pytest

from ros2_projfusion.sync import FrameSynchronizer, SyncedPair

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000  # realistic epoch stamps


def make_streams(n, *, seed, cam_period_ms=100.0, drop_image=0.1, drop_points=0.1,
                 cam_latency_ms=20.0, lidar_latency_ms=40.0, arrival_jitter_ms=60.0,
                 start_ns=T0, with_arrival=False):
    """Camera at 1/period with LiDAR stamped 3..8 ms later (+-0.5 ms jitter).

    Returns (events in arrival order, true pairs {image_stamp: points_stamp} of
    frames where neither side was dropped, #images without partner, #points without).
    Items are ("img", k) / ("pts", k) so a mismatch is detectable from the item alone.
    """
    rng = random.Random(seed)
    events, truth = [], {}
    lonely_img = lonely_pts = 0
    for k in range(n):
        t_img = start_ns + int(k * cam_period_ms * MS) + rng.randint(-200_000, 200_000)
        t_pts = t_img + int(rng.uniform(3.0, 8.0) * MS) + rng.randint(-500_000, 500_000)
        keep_img = rng.random() >= drop_image
        keep_pts = rng.random() >= drop_points
        if keep_img:
            arrive = t_img + (cam_latency_ms + rng.uniform(0, arrival_jitter_ms)) * MS
            events.append((arrive, "image", t_img, ("img", k)))
        if keep_pts:
            arrive = t_pts + (lidar_latency_ms + rng.uniform(0, arrival_jitter_ms)) * MS
            events.append((arrive, "points", t_pts, ("pts", k)))
        if keep_img and keep_pts:
            truth[t_img] = t_pts
        elif keep_img:
            lonely_img += 1
        elif keep_pts:
            lonely_pts += 1
    events.sort(key=lambda e: e[0])
    if with_arrival:
        return events, truth, lonely_img, lonely_pts
    return [(kind, stamp, item) for _, kind, stamp, item in events], truth, lonely_img, lonely_pts


def feed(sync, events):
    pairs = []
    for kind, stamp, item in events:
        new = sync.add_image(stamp, item) if kind == "image" else sync.add_points(stamp, item)
        assert [p.image_stamp_ns for p in new] == sorted(p.image_stamp_ns for p in new)
        pairs.extend(new)
    return pairs


def assert_correct(pairs):
    for p in pairs:
        assert isinstance(p, SyncedPair)
        assert p.image[1] == p.points[1], f"mismatched pair {p.image} / {p.points}"
        assert p.dt_ns == p.points_stamp_ns - p.image_stamp_ns


@pytest.mark.parametrize("seed", range(6))
def test_shuffled_lossy_streams_recover_every_pair(seed):
    events, truth, lonely_img, lonely_pts = make_streams(300, seed=seed)
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    pairs = feed(sync, events) + sync.flush()
    assert_correct(pairs)
    assert {p.image_stamp_ns: p.points_stamp_ns for p in pairs} == truth
    assert len(pairs) == len(truth)
    st = sync.stats()
    assert st["matched"] == len(truth) == sync.matched
    assert st["unmatched_dropped"] == lonely_img + lonely_pts
    assert (st["queue_overflow"], st["out_of_order"], st["late"]) == (0, 0, 0)
    assert st["pending_images"] == st["pending_points"] == 0


@pytest.mark.parametrize("seed", range(3))
def test_reordering_within_a_stream(seed):
    # arrival jitter 160 ms > camera period: messages of one stream overtake each other
    events, truth, lonely_img, lonely_pts = make_streams(200, seed=100 + seed,
                                                         arrival_jitter_ms=160.0)
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10, max_lateness_s=0.25)
    pairs = list(sync.iter_matched(events))
    assert_correct(pairs)
    assert {p.image_stamp_ns: p.points_stamp_ns for p in pairs} == truth
    st = sync.stats()
    assert st["unmatched_dropped"] == lonely_img + lonely_pts
    assert st["out_of_order"] == 0


def test_unmatched_items_age_out_before_flush():
    events, truth, lonely_img, lonely_pts = make_streams(200, seed=7, drop_image=0.3,
                                                         drop_points=0.3)
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    pairs = feed(sync, events)
    st = sync.stats()
    # only the stream tails (within slop + lateness of the end) may still be pending
    assert st["pending_images"] + st["pending_points"] <= 4
    assert st["unmatched_dropped"] + st["pending_images"] + st["pending_points"] >= \
        lonely_img + lonely_pts
    pairs += sync.flush()
    assert_correct(pairs)
    assert len(pairs) == len(truth)
    assert sync.stats()["unmatched_dropped"] == lonely_img + lonely_pts


def test_nearest_stamp_and_slop_boundary():
    sync = FrameSynchronizer(slop_s=0.010)
    sync.add_points(T0, "p0")
    sync.add_points(T0 + 20 * MS, "p20")
    (pair,) = sync.add_image(T0 + 12 * MS, "i12")       # 8 ms to p20 beats 12 ms to p0
    assert (pair.image, pair.points, pair.dt_ns) == ("i12", "p20", 8 * MS)

    sync = FrameSynchronizer(slop_s=0.010)
    sync.add_points(T0, "p")
    sync.add_points(T0 + 200 * MS, "p_next")
    (pair,) = sync.add_image(T0 + 10 * MS, "i")        # |dt| == slop is accepted
    assert pair.points == "p"
    sync = FrameSynchronizer(slop_s=0.010)
    sync.add_points(T0, "p")
    sync.add_points(T0 + 200 * MS, "p_next")
    assert sync.add_image(T0 + 10 * MS + 1, "i") == []  # 1 ns beyond slop
    assert sync.flush() == []
    assert sync.stats()["matched"] == 0


def test_image_waits_until_points_stream_reaches_its_stamp():
    sync = FrameSynchronizer(slop_s=0.05)
    sync.add_points(T0 - 30 * MS, "early")
    assert sync.add_image(T0, "img") == []              # a nearer cloud may still come
    (pair,) = sync.add_points(T0 + 5 * MS, "near")
    assert pair.points == "near"
    assert sync.stats()["pending_points"] == 1          # "early" still waiting for a partner


def test_fast_camera_gives_each_cloud_its_nearest_image():
    # 30 Hz camera, 10 Hz LiDAR stamped 25 ms after every third image
    sync = FrameSynchronizer(slop_s=0.05, queue_size=20)
    events = []
    for k in range(60):
        t = T0 + int(k * 1e9 / 30)
        events.append((t + 2 * MS, "image", t, ("img", k)))
    for j in range(20):
        t = T0 + int(3 * j * 1e9 / 30) + 25 * MS
        events.append((t + 30 * MS, "points", t, ("pts", j)))
    events.sort()
    img_stamps = [T0 + int(k * 1e9 / 30) for k in range(60)]
    pairs = list(sync.iter_matched((kind, s, it) for _, kind, s, it in events))
    assert len(pairs) == 20
    for p in pairs:
        nearest = min(img_stamps, key=lambda s: abs(s - p.points_stamp_ns))
        assert p.image_stamp_ns == nearest
    assert sync.stats()["unmatched_dropped"] == 40


def test_bag_loop_is_detected_and_sync_recovers():
    events, truth, *_ = make_streams(40, seed=3, drop_image=0, drop_points=0)
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    first = feed(sync, events)
    assert_correct(first)
    second = feed(sync, events)  # the bag loops: same stamps again
    second += sync.flush()
    assert_correct(second)
    st = sync.stats()
    assert st["out_of_order"] == 1
    assert len(first) == len(second) == len(truth) == 40
    assert len(first) + len(second) == st["matched"]
    # after the loop the newest pairs are the bag's last ones again
    assert second[-1].image_stamp_ns == max(truth)


def test_bag_loop_with_lagging_lidar():
    # the LiDAR stream lags 300 ms, so pre-loop clouds arrive after post-loop images
    events, truth, *_ = make_streams(30, seed=4, drop_image=0, drop_points=0,
                                     lidar_latency_ms=300.0, arrival_jitter_ms=10.0,
                                     with_arrival=True)
    span = 30 * 100 * MS  # the bag restarts right after its last image
    merged = sorted(events + [(a + span, k, s, it) for a, k, s, it in events],
                    key=lambda e: e[0])
    pos = [i for i, e in enumerate(merged) if e[0] >= span + T0][0]
    assert any(e[1] == "points" and e[2] > T0 + span - 500 * MS for e in merged[pos:])
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    pairs = feed(sync, [(k, s, it) for _, k, s, it in merged]) + sync.flush()
    assert_correct(pairs)
    st = sync.stats()
    assert st["out_of_order"] == 1          # counted once, not once per stream
    assert st["late"] > 0                   # the pre-loop stragglers
    cut = next(i for i in range(1, len(pairs))
               if pairs[i].image_stamp_ns < pairs[i - 1].image_stamp_ns)
    before, after = pairs[:cut], pairs[cut:]
    # pairs whose LiDAR half was still in flight at the loop are lost (~ lag / period) ...
    assert len(before) >= len(truth) - 3
    # ... but no pair after the loop is: the stragglers did not disturb the new epoch
    assert {p.image_stamp_ns: p.points_stamp_ns for p in after} == truth


def test_single_bogus_old_stamp_does_not_stall_the_sync():
    events, truth, *_ = make_streams(60, seed=5, drop_image=0, drop_points=0)
    bogus_at = next(i for i, e in enumerate(events) if e[0] == "image"
                    and e[1] > T0 + 3_000 * MS)
    events = events[:bogus_at] + [("image", T0 - 10**12, ("img", -1))] + events[bogus_at:]
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    pairs = feed(sync, events) + sync.flush()
    assert_correct(pairs)
    assert sync.stats()["out_of_order"] == 1
    assert len(pairs) >= len(truth) - 3
    assert pairs[-1].image_stamp_ns == max(truth)


def test_pop_newest_for_the_live_node():
    events, truth, *_ = make_streams(100, seed=11)
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    popped, last = [], None
    for i, (kind, stamp, item) in enumerate(events):
        (sync.add_image if kind == "image" else sync.add_points)(stamp, item)
        if i % 5 == 4:  # the timer runs slower than the streams
            p = sync.pop_newest()
            if p is not None:
                assert truth[p.image_stamp_ns] == p.points_stamp_ns
                assert last is None or p.image_stamp_ns > last
                last = p.image_stamp_ns
                popped.append(p)
    st = sync.stats()
    assert len(popped) > 20
    assert st["matched"] == len(popped) + st["superseded"] + st["ready"]
    assert st["out_of_order"] == 0
    assert_correct(popped)


def test_pop_newest_consumes_older_and_rejects_late():
    sync = FrameSynchronizer(slop_s=0.05)
    sync.add_image(T0, "i0")
    sync.add_points(T0 + 5 * MS, "p0")
    sync.add_image(T0 + 100 * MS, "i1")
    sync.add_points(T0 + 105 * MS, "p1")
    sync.add_image(T0 + 150 * MS, "lonely")   # no partner yet, newer than the pair
    p = sync.pop_newest()
    assert (p.image, p.points) == ("i1", "p1")
    assert sync.pop_newest() is None
    st = sync.stats()
    assert st["superseded"] == 1 and st["pending_images"] == 1
    assert sync.add_image(T0 + 50 * MS, "late") == []   # older than what was consumed
    assert sync.stats()["late"] == 1
    (p2,) = sync.add_points(T0 + 155 * MS, "p2")
    assert p2.image == "lonely"


def test_queue_overflow_when_lidar_is_silent():
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    for k in range(15):
        assert sync.add_image(T0 + k * 100 * MS, k) == []
    st = sync.stats()
    assert st["queue_overflow"] == 5 and st["pending_images"] == 10
    # LiDAR comes back: the newest queued image gets its partner
    (p,) = sync.add_points(T0 + 14 * 100 * MS + 4 * MS, "p")
    assert p.image == 14


def test_camera_info_latest_wins_and_is_attached():
    sync = FrameSynchronizer()
    sync.set_camera_info("info-a")
    sync.set_camera_info("info-b")
    assert sync.camera_info == "info-b"
    sync.add_points(T0, "p")
    (p,) = sync.add_image(T0, "i")
    assert p.camera_info == "info-b"
    events = [("camera_info", 0, "info-c"), ("points", T0 + MS * 100, "p"),
              ("image", T0 + MS * 101, "i")]
    (p,) = list(sync.iter_matched(events))
    assert p.camera_info == "info-c"
    with pytest.raises(ValueError, match="kind"):
        list(sync.iter_matched([("imu", 0, None)]))


def test_threads():
    sync = FrameSynchronizer(slop_s=0.05, queue_size=10)
    n = 400
    popped = []
    done = threading.Event()

    def images():
        for k in range(n):
            sync.add_image(T0 + k * 100 * MS, ("img", k))

    def points():
        for k in range(n):
            sync.add_points(T0 + k * 100 * MS + 5 * MS, ("pts", k))

    def timer():
        while not done.is_set():
            p = sync.pop_newest()
            if p is not None:
                popped.append(p)

    threads = [threading.Thread(target=f) for f in (images, points)]
    t_timer = threading.Thread(target=timer)
    t_timer.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done.set()
    t_timer.join()
    assert_correct(popped)
    st = sync.stats()
    assert st["matched"] == len(popped) + st["superseded"] + st["ready"]
    stamps = [p.image_stamp_ns for p in popped]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def test_reset_and_argument_validation():
    sync = FrameSynchronizer()
    sync.add_image(T0, "i")
    sync.reset()
    assert sync.stats()["pending_images"] == 0
    for kw in ({"slop_s": -1}, {"queue_size": 0}, {"max_lateness_s": -0.1},
               {"loop_threshold_s": 0}):
        with pytest.raises(ValueError):
            FrameSynchronizer(**kw)
