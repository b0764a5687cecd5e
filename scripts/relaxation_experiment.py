"""Experiment (not in the product): does pushing apart clustered particles after each
step help the shipped models' rollouts? After Simulator.step, pairs of particles closer
than DMIN spacings (not both rigid) are pushed apart for 2 Jacobi iterations and the
moved particles' velocities follow; full-length M3SE on the first N validation episodes.

    PYTHONPATH=. python scripts/relaxation_experiment.py fluid_shake 3 0.1 0.2 0.3 0.4 0.5

Numbers: docs/training_regime.md ("Relaxation of clustering at inference").
"""
import numpy as np, sys
from scipy.spatial import cKDTree
from tie_ros.sim import checkpoint, rollout as R
from tie_ros.sim.rollout import timed_rollout
from tie_ros.core.metrics import m3se
from tie_ros.tools.evaluate import load_sources
d, n = sys.argv[1], int(sys.argv[2]); dmins = [float(x) for x in sys.argv[3:]]
ckpt = checkpoint.Checkpoint.load(checkpoint.resolve(f"{d}_tie_plus"))
srcs = load_sources([f"data_now/{d}"], "valid")[0][:n]
orig = R.Simulator.step
def relaxed(dmin_sp, iters=2):
    def step(self, state, c, g):
        new = orig(self, state, c, g)
        if dmin_sp <= 0: return new
        dmin = dmin_sp * self.spacing
        x = new.positions.copy()
        free = np.array([self.material_kinds[k] != "rigid" for k in new.material])
        for _ in range(iters):
            pairs = cKDTree(x).query_pairs(dmin, output_type="ndarray")
            if len(pairs) == 0: break
            i, j = pairs[:, 0], pairs[:, 1]
            v = x[i] - x[j]; r = np.linalg.norm(v, axis=1, keepdims=True)
            push = 0.5 * (dmin - r) * v / np.maximum(r, 1e-9)
            wi = free[i][:, None]; wj = free[j][:, None]
            share_i = np.where(wj, 0.5, 1.0) * wi; share_j = np.where(wi, 0.5, 1.0) * wj
            dx = np.zeros_like(x)
            np.add.at(dx, i, 2 * push * share_i); np.add.at(dx, j, -2 * push * share_j)
            x += dx * 0.5
        moved = (x != new.positions).any(1)
        vel = new.velocity_history[-1]
        vel[moved] = (x[moved] - state.positions[moved]) / self.dt
        new.positions = x
        return new
    return step
for dm in [0.0] + dmins:
    R.Simulator.step = relaxed(dm)
    errs = []
    for s in srcs:
        ep = s.episode
        sim = ckpt.simulator(ep.container_walls, ep.gripper_shapes, checkpoint.RuntimeOptions())
        p, _, _ = timed_rollout(sim, ep, None)
        p = np.asarray(p); errs.append(m3se(p[1:], ep.positions[1:len(p)], ep.particle_material))
    print(d, "dmin", dm, "M3SE", np.mean(errs), [f"{e:.5f}" for e in errs], flush=True)
