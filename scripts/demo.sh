#!/usr/bin/env bash
# The main job on the bundled default: start the predictor node (its own process, found
# through the ament index as `ros2 run` does) with the shipped RiceGrip TIE+ checkpoint,
# replay the shipped bag's gripper poses and /clock into it over real ROS 2 topics, and
# score what it publishes against the bag's ground truth (rate, step time, error, picture).
set -euo pipefail
cd "$(dirname "$0")/.."
set +u; source install/setup.bash; set -u  # colcon's setup scripts read unset variables
python=.venv/bin/python
prefix=$($python -c "from ament_index_python.packages import get_package_prefix as p; print(p('tie_ros'))")
out=out/demo
"$prefix/lib/tie_ros/evaluate" --live --checkpoint rice_grip_tie_plus bags/rice_grip --output "$out"
$python - "$out" <<'PY'
import json, sys
row = json.load(open(f"{sys.argv[1]}/metrics.json"))[0]
print(f"\npredictor on bags/rice_grip ({row['particles']} particles, {row['frames']} frames):")
print(f"  node step time        {row['ms_per_step_median']:.1f} ms (model dt 16.7 ms)")
print(f"  pose -> cloud latency {row['latency_ms_median']:.1f} ms median, {row['latency_ms_p95']:.1f} ms p95")
print(f"  replay rate achieved  {row['replay_rate_hz']:.1f} frames/s (lock-step with the node)")
print(f"  position M3SE         {row['position_m3se']:.3g} m^2 over the rollout, "
      f"{row['position_h1']:.3g} after 1 step, {row['position_h10']:.3g} after 10")
print(f"  leaks                 {row['outside_container_max']} particle(s) outside the container, "
      f"{row['inside_gripper_max']} inside a gripper (most at any frame)")
print(f"  picture               {sys.argv[1]}/snapshots_rice_grip_tie_plus_rice_grip.png")
PY
