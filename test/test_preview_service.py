"""PreviewService (tie_ros.runtime.preview_service): the node's preview bookkeeping without
rclpy or DDS. A real Twin (random-weight TIE+), real plan messages converted by
ros_convert, a real preview worker process; what the node would publish is recorded."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from ros_helpers import plan_msg, save_test_checkpoint, small_scene
from tie_ros.ros import ros_convert as rc
from tie_ros.runtime.preview_service import PLAN_QUEUE_DEPTH, PreviewService
from tie_ros.runtime.twin_build import twin_from_episode
from tie_ros.sim.checkpoint import Checkpoint

DT = 1.0 / 60.0
G0 = np.array([[0.05, 0, 0.1, 0, 0, 0, 1], [0.10, 0, 0.1, 0, 0, 0, 1]])
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    from tie_ros.data.bags import write_episode_bag
    folder = tmp_path_factory.mktemp("preview_service")
    scene = small_scene(particles=60)
    ckpt = save_test_checkpoint(folder / "tiny.pt", scene, radius=0.04)
    return scene, ckpt, write_episode_bag(scene, folder / "scene_bag")


@pytest.fixture
def twin(scene_files):
    scene, ckpt, _bag = scene_files
    twin = twin_from_episode(Checkpoint.load(ckpt), scene, scene_name="synthetic", model_name="tiny")
    twin.tick(1.0)
    return twin


class Recorder:
    """What the node does with the service's reports and results: count the rejections on
    the twin (as NodeCore.rejected), keep the log lines, the clouds and done fields."""

    def __init__(self, twin, max_steps: int = 150):
        self.twin, self.max_steps = twin, max_steps
        self.reported, self.warned, self.done, self.clouds, self.threads = [], [], [], [], []
        self.hold = threading.Event()
        self.hold.set()
        self.service = PreviewService(self.handle, self.report, self.warn)

    def report(self, err, twin=None):
        if not getattr(err, "counted", False):   # the twin counts its own refusals
            (twin or self.twin).count_rejection(err)
        self.reported.append(err.reason)

    def warn(self, key, text, level="warning"):
        self.warned.append((key, level, text))

    def handle(self, msg):
        self.threads.append(threading.current_thread().name)
        self.hold.wait(30)
        twin = self.twin
        self.done.append(self.service.run(twin, lambda: rc.plan_to_points(msg, twin.gripper_names, "world"),
                                          self.max_steps, lambda state, t: self.clouds.append((t, state))))

    def wait(self, count: int, timeout: float = 60.0) -> list[dict]:
        end = time.monotonic() + timeout
        while len(self.done) < count and time.monotonic() < end:
            time.sleep(0.01)
        assert len(self.done) >= count, self.done
        return self.done


def test_plans_roll_out_in_arrival_order_on_the_preview_thread(twin):
    rec = Recorder(twin)
    rec.service.start()
    try:
        g1 = G0.copy()
        g1[:, 0] += 0.02
        for k in range(3):
            assert rec.service.submit(plan_msg([(0.1, G0), (0.1 + (k + 1) * 5 * DT, g1)], stamp_s=100.0 + k)) is None
        done = rec.wait(3)
    finally:
        rec.service.close()
    assert rec.threads == ["previews"] * 3
    assert [d["start_stamp"] for d in done] == [100.0, 101.0, 102.0]
    assert all(d["ok"] and d["ran_in"] == "node thread" and d["reason"] == "" for d in done), done
    assert [d["steps"] for d in done] == [11, 16, 21]                      # 0.1 s + 5, 10, 15 steps
    assert done[0]["last_stamp"] == pytest.approx(100.0 + 0.1 + 5 * DT)
    stamps = [t for t, _ in rec.clouds[:11]]
    np.testing.assert_allclose(stamps, 100.0 + np.minimum(DT * np.arange(1, 12), 0.1 + 5 * DT), atol=1e-9)
    assert not rec.reported and not rec.warned
    assert twin.events["preview"] == 3 and twin.state.time == pytest.approx(1.0)   # the live twin untouched


def test_a_full_queue_refuses_the_next_plan_as_busy(twin):
    rec = Recorder(twin)
    rec.hold.clear()                     # the first plan holds the preview thread
    rec.service.start()
    try:
        assert rec.service.submit(plan_msg([(DT, G0)], stamp_s=1000.0)) is None
        end = time.monotonic() + 10
        while not rec.threads and time.monotonic() < end:   # taken off the queue
            time.sleep(0.01)
        for k in range(PLAN_QUEUE_DEPTH):
            assert rec.service.submit(plan_msg([(DT, G0)], stamp_s=1001.0 + k)) is None
        refused = rec.service.submit(plan_msg([(DT, G0)], stamp_s=2000.0))
        assert refused == dict(ok=False, steps=0, start_stamp=0.0,
                               reason=f"preview_busy: preview refused: {PLAN_QUEUE_DEPTH} plans already waiting")
        assert rec.reported == ["preview_busy"] and twin.rejected["preview_busy"] == 1
        rec.hold.set()
        done = rec.wait(1 + PLAN_QUEUE_DEPTH)
    finally:
        rec.hold.set()
        rec.service.close()
    assert [d["start_stamp"] for d in done] == [1000.0 + k for k in range(1 + PLAN_QUEUE_DEPTH)]


def test_refused_plans_are_reported_and_answered(twin):
    rec = Recorder(twin, max_steps=10)
    cases = {"bad_plan": plan_msg([(0.5, G0)], names=("finger_0", "elbow")),    # unknown joint (ros_convert)
             "gripper_count": plan_msg([(0.5, G0[:1])], names=("finger_0",)),   # a gripper missing
             "empty_plan": plan_msg([]),                                         # the twin refuses these
             "plan_too_long": plan_msg([(1.0, G0)])}                            # 60 steps > 10
    for reason, msg in cases.items():
        rec.handle(msg)
        done = rec.done[-1]
        assert not done["ok"] and done["steps"] == 0 and done["reason"].startswith(f"{reason}: "), done
        assert rec.reported[-1] == reason and twin.rejected[reason] == 1
    assert twin.status(1.0)["last_rejection"].startswith("plan spans 60 steps")
    assert not rec.warned and not rec.clouds


def test_a_failing_rollout_is_a_done_message_and_an_error_line(twin):
    rec = Recorder(twin)
    msg = plan_msg([(5 * DT, G0)], stamp_s=3.0)

    def publish(state, t):
        raise RuntimeError("publisher gone")
    done = rec.service.run(twin, lambda: rc.plan_to_points(msg, twin.gripper_names, "world"), 100, publish)
    assert done == dict(ok=False, steps=0, start_stamp=0.0, reason="error: RuntimeError: publisher gone")
    assert rec.warned == [("preview_error", "error", "preview failed: RuntimeError: publisher gone")]
    # an unstamped plan starts at the twin's state time
    done = rec.service.run(twin, lambda: rc.plan_to_points(plan_msg([(DT, G0)]), twin.gripper_names, "world"),
                           100, lambda state, t: None)
    assert done["ok"] and done["start_stamp"] == twin.state.time == pytest.approx(1.0)


def test_without_a_worker_previews_stay_on_the_thread(twin):
    rec = Recorder(twin)
    assert rec.service.worker_status() == "off (previews on a node thread)"
    assert rec.service.use_worker({"preview_worker": False}) is None
    assert rec.service.worker is None and rec.service.ready_worker() is None
    rec.service.close()                              # never started: nothing to stop
    rec.service.close()


def wait_ready(service, timeout=180.0) -> bool:
    end = time.monotonic() + timeout
    while service.worker_status() == "starting" and time.monotonic() < end:
        time.sleep(0.05)
    return service.worker_status() == "ready"


def test_the_worker_is_started_used_replaced_and_closed(twin, scene_files):
    _scene, ckpt, bag = scene_files
    p = dict(checkpoint=str(ckpt), scene=str(bag), device="cpu", precision="auto", torch_threads=1,
             preview_worker=True)
    rec = Recorder(twin)
    try:
        assert rec.service.use_worker(p) is None
        first = rec.service.worker
        assert rec.service.worker_status() in ("starting", "ready")
        assert wait_ready(rec.service), rec.service.worker_status()
        assert rec.service.ready_worker() is first
        msg = plan_msg([(0.5, G0)], stamp_s=5.0)
        rec.handle(msg)
        there = [state.positions for _t, state in rec.clouds]
        assert rec.done[-1]["ok"] and rec.done[-1]["ran_in"] == "worker", rec.done
        rec.service.use_worker({**p, "torch_threads": 0})      # a parameter change: a new worker
        assert first.state == "closed" and rec.service.worker is not first
        rec.service.use_worker({**p, "preview_worker": False})
        assert rec.service.worker_status() == "off (previews on a node thread)"
        rec.clouds.clear()
        rec.handle(msg)
        assert rec.done[-1]["ran_in"] == "node thread" and rec.done[-1]["steps"] == len(there) == 30
        np.testing.assert_allclose([state.positions for _t, state in rec.clouds], there, atol=1e-5)
        assert rec.service.use_worker(p) is None
        last = rec.service.worker
    finally:
        rec.service.close()
    assert last.state == "closed"
