"""Planner previews as plain logic (no rclpy): roll a plan out on the twin, in the
preview worker while it answers, and say how it went in the ~/preview/done fields."""
from __future__ import annotations

import time

from tie_ros.runtime.twin_inputs import InputRejected


def run_preview(twin, points, start: float, max_steps: int, worker, publish) -> tuple[dict, InputRejected | None]:
    """Roll `points` (twin.PlanPoint list) out from the twin's state; `publish(state,
    stamp)` gets each step's state stamped `start` + time from start. `worker`: a ready
    preview_worker.PreviewWorker or None. -> (the done message's fields, the rejection
    if the plan was refused)."""
    began = time.perf_counter()
    lost = twin.events["preview_worker_lost"]
    try:
        result = twin.preview(points, int(max_steps), lambda _k, t, state: publish(state, start + t), worker=worker)
    except InputRejected as err:
        return dict(ok=False, steps=0, elapsed_ms=round(1000 * (time.perf_counter() - began), 2), start_stamp=start,
                    reason=f"{err.reason}: {err}"), err
    ran_in = "node thread" if worker is None else \
        "worker" if twin.events["preview_worker_lost"] == lost else "worker, then node thread"
    return dict(ok=True, steps=len(result.states), elapsed_ms=round(1000 * (time.perf_counter() - began), 2),
                rollout_ms=round(1000 * result.elapsed_s, 2), start_stamp=start,
                last_stamp=start + float(result.times_from_start[-1]), dt=twin.dt, ran_in=ran_in, reason=""), None
