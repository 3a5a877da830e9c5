"""Batched in-hand RL environment for IMCopilot (DESIGN §7), numpy on CPU.

N environments, each with its own ``MjModel`` copy (domain randomization writes into it) and
``MjData``, stepped in worker threads: ``mj_step(m, d, nstep)`` releases the GIL, so two threads
use two cores. Everything else is vectorized numpy over the batch.

Policy observation (``[N, 150]`` for history 3): ``history × [q̂ (22), q̂_target (22)]`` newest
first, with ``q̂`` the joint position scaled to [−1, 1] over its range; fingertip forces
``[5 × 3]`` in the tip frames over ``force_scale``, clipped to ±3; the target axis (3).
Privileged (``[N, 19]``): object position relative to the grasp rest point ×20, quaternion
(w, x, y, z), linear velocity ×5, angular velocity (world) ×0.2, mass / nominal, CoM offset ×100,
friction multiplier, scale. The critic sees ``[policy ‖ privileged]``.
Actions ``Δθ ∈ [−1, 1]^22`` (contract hand order); ``q_t = clip(q_{t−1} + λ·Δθ)`` is the PD target.
"""

from __future__ import annotations

import copy
from concurrent.futures import ThreadPoolExecutor
from typing import Final

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim.envs.config import InHandConfig
from sim.objects import get_object
from sim.scenes import inhand as ih

NUM_ACTIONS: Final = emb.HAND_DOF
PRIV_DIM: Final = 19
TERMS: Final = ("rot", "still", "grasp", "linvel", "work", "torque", "pose_diff", "drop")
GRASP_FORCE: Final = 0.3
"""N: a fingertip reading above this (plus its own weight) counts as pressing the object."""


def obs_dim(cfg: InHandConfig) -> int:
    return cfg.history * 2 * NUM_ACTIONS + 5 * 3 + 3


class InHandVecEnv:
    """N in-hand environments; auto-resets terminated/timed-out envs inside ``step``.

    Attributes:
        cfg: the frozen config. num_envs, num_actions, max_episode_length: sizes.
        episode_length_buf: ``[N]`` int steps since reset (writable, e.g. for random starts).
        rotation: ``[N]`` angle (rad) accumulated about the target axis since reset.
    """

    def __init__(self, cfg: InHandConfig) -> None:
        self.cfg = cfg
        self.num_envs, self.num_actions = cfg.num_envs, NUM_ACTIONS
        self.max_episode_length = cfg.max_episode_length
        self.spec = get_object(cfg.obj)
        base = mujoco.MjModel.from_xml_string(ih.inhand_xml(cfg.obj))
        base.opt.timestep = cfg.timestep
        self.idx = ih.InHandIndex.of(base)
        base.body_sameframe[self.idx.obj_body] = 0  # the CoM offset moves the inertial frame
        base.body_simple[self.idx.obj_body] = 0
        self.models = [copy.deepcopy(base) for _ in range(cfg.num_envs)]
        self.datas = [mujoco.MjData(m) for m in self.models]
        self._base = _BaseParams(base, self.idx)
        self.grasp = ih.grasp_pose(cfg.obj)
        jnt = base.actuator_trnid[:, 0]
        self.q_lo, self.q_hi = base.jnt_range[jnt, 0].copy(), base.jnt_range[jnt, 1].copy()
        self.axis = np.tile(ih.axis_vector(cfg.axis), (cfg.num_envs, 1))
        self.dt = cfg.substeps * cfg.timestep
        n, h = cfg.num_envs, cfg.history
        self.q, self.dq, self.tau = (np.zeros((n, NUM_ACTIONS)) for _ in range(3))
        self.obj_qpos, self.obj_qvel, self.tips = np.zeros((n, 7)), np.zeros((n, 6)), np.zeros((n, 30))
        self.targets, self.q_grasp = np.zeros((n, NUM_ACTIONS)), np.zeros((n, NUM_ACTIONS))
        self.hist = np.zeros((n, h, 2 * NUM_ACTIONS))
        self.prev_quat = np.zeros((n, 4))
        self.rotation = np.zeros(n)
        self.episode_length_buf = np.zeros(n, dtype=np.int64)
        self.ep_sums = {t: np.zeros(n) for t in TERMS}
        self.dr = np.zeros((n, 6))  # mass ratio, com xyz, friction ratio, scale
        self.rest = np.zeros((n, 3))
        self.radius = np.full(n, self.spec.radius)
        self.wrench = np.zeros((n, 6))
        self.rngs = [np.random.default_rng((cfg.seed, i)) for i in range(n)]
        self._rng = np.random.default_rng((cfg.seed, n))
        k = max(1, min(cfg.num_threads, n))
        self._chunks = [list(range(n))[i::k] for i in range(k)]
        self._pool = ThreadPoolExecutor(k, thread_name_prefix="inhand") if k > 1 else None
        self._views = [(d.ctrl, d.qpos, d.qvel, d.actuator_force, d.sensordata, d.xfrc_applied) for d in self.datas]
        self._all = np.ones(n, dtype=bool)

    # --- stepping ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Reset every env (re-seeding their generators when ``seed`` is given); returns obs."""
        if seed is not None:
            self.rngs = [np.random.default_rng((seed, i)) for i in range(self.num_envs)]
            self._rng = np.random.default_rng((seed, self.num_envs))
        self._reset_envs(np.arange(self.num_envs))
        return self.observations()

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, dict[str, float]]]:
        """Advance one control step.

        Args:
            actions: ``[N, 22]`` Δθ, clipped to [−1, 1].
        Returns:
            obs (after auto-reset), reward ``[N]``, terminated ``[N]`` (drop), truncated ``[N]``
            (time-out), info with ``info["episode"]`` (per-term episode sums per second, rotation)
            when some env finished.
        """
        a = np.clip(np.nan_to_num(np.asarray(actions, dtype=float)), -1.0, 1.0)
        self.targets = np.clip(self.targets + self.cfg.action_scale * a, self.q_lo, self.q_hi)
        self._perturb()
        self._run(self._step_chunk)
        self.episode_length_buf += 1
        quat = self.obj_qpos[:, 3:]
        inc = ih.rotation_increment(self.prev_quat, quat, self.axis)
        self.prev_quat = quat.copy()
        self.rotation += inc
        drop = ih.dropped(self.obj_qpos[:, :3], self.radius)
        terms = self.reward_terms(inc / self.dt, drop)
        sc = self.cfg.rewards
        reward = np.zeros(self.num_envs)
        for name, val in terms.items():
            reward += getattr(sc, name) * val
            self.ep_sums[name] += getattr(sc, name) * val
        self._push_history()
        truncated = (self.episode_length_buf >= self.max_episode_length) & ~drop
        done = drop | truncated
        info: dict[str, dict[str, float]] = {}
        if done.any():
            info["episode"] = self._episode_stats(done, drop)
            self._reset_envs(np.flatnonzero(done))
        return self.observations(), reward, drop, truncated, info

    def reward_terms(self, rot_vel: np.ndarray, drop: np.ndarray) -> dict[str, np.ndarray]:
        """Unscaled named terms ``[N]`` from the current buffers (see ``RewardScales``)."""
        v = self.obj_qvel[:, :3]
        w = np.linalg.norm(self.obj_qvel[:, 3:], axis=1)
        c = self.cfg.rot_clip
        return {
            "rot": np.clip(rot_vel, -c, c),
            "still": np.exp(-np.linalg.norm(v, axis=1) / 0.02 - w / 0.5),
            "grasp": (np.linalg.norm(self.tips.reshape(-1, 5, 6)[:, :, :3], axis=2) > GRASP_FORCE).mean(axis=1),
            "linvel": np.abs(v).sum(axis=1),
            "work": np.abs(self.tau * self.dq).sum(axis=1),
            "torque": (self.tau**2).sum(axis=1),
            "pose_diff": ((self.q - self.q_grasp) ** 2).sum(axis=1),
            "drop": drop.astype(float),
        }

    def observations(self) -> dict[str, np.ndarray]:
        """``{"policy": [N, obs_dim], "critic": [N, obs_dim + 19]}`` float32."""
        forces = np.clip(self.tips.reshape(-1, 5, 6)[:, :, :3] / self.cfg.force_scale, -3.0, 3.0)
        policy = np.concatenate([self.hist.reshape(self.num_envs, -1), forces.reshape(self.num_envs, -1), self.axis], 1)
        return {
            "policy": policy.astype(np.float32),
            "critic": np.concatenate([policy, self.privileged()], 1).astype(np.float32),
        }

    def privileged(self) -> np.ndarray:
        """``[N, 19]`` object state and physical parameters (see module docstring)."""
        quat = self.obj_qpos[:, 3:]
        w_world = _rotate(quat, self.obj_qvel[:, 3:])
        return np.concatenate(
            [
                20.0 * (self.obj_qpos[:, :3] - self.rest),
                quat,
                5.0 * self.obj_qvel[:, :3],
                0.2 * w_world,
                self.dr[:, :1],
                100.0 * self.dr[:, 1:4],
                self.dr[:, 4:6],
            ],
            1,
        )

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    # --- internals --------------------------------------------------------------------------

    def _run(self, fn, mask: np.ndarray | None = None) -> None:  # type: ignore[no-untyped-def]
        chunks = self._chunks if mask is None else [[i for i in c if mask[i]] for c in self._chunks]
        if self._pool is None:
            for c in chunks:
                fn(c)
        else:
            list(self._pool.map(fn, chunks))

    def _step_chunk(self, envs: list[int]) -> None:
        nstep, models, datas, views = self.cfg.substeps, self.models, self.datas, self._views
        perturb = self.cfg.perturb.force > 0 or self.cfg.perturb.torque > 0
        body = self.idx.obj_body
        for i in envs:
            ctrl = views[i][0]
            ctrl[:] = self.targets[i]
            if perturb:
                views[i][5][body] = self.wrench[i]
            mujoco.mj_step(models[i], datas[i], nstep)
            self._read(i)

    def _read(self, i: int) -> None:
        _, qpos, qvel, force, sens, _ = self._views[i]
        idx = self.idx
        self.q[i] = qpos[idx.hand_qpos]
        self.dq[i] = qvel[idx.hand_dof]
        self.tau[i] = force
        self.obj_qpos[i] = qpos[idx.obj_qpos]
        self.obj_qvel[i] = qvel[idx.obj_dof]
        self.tips[i] = sens[idx.tip_sensors]

    def _reset_envs(self, envs: np.ndarray) -> None:
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[envs] = True
        self._run(self._reset_chunk, mask)
        self.prev_quat[envs] = self.obj_qpos[envs, 3:]
        self.rotation[envs] = 0.0
        self.episode_length_buf[envs] = 0
        self.wrench[envs] = 0.0
        for t in TERMS:
            self.ep_sums[t][envs] = 0.0
        cur = np.concatenate([self._unscale(self.q[envs]), self._unscale(self.targets[envs])], 1)
        self.hist[envs] = cur[:, None, :]

    def _reset_chunk(self, envs: list[int]) -> None:
        for i in envs:
            m, d, rng = self.models[i], self.datas[i], self.rngs[i]
            upright = 0.2 if self.spec.shape != "sphere" else None
            for _ in range(4):  # a draw whose grasp never settles (e.g. small and slippery) is redrawn
                scale = self._randomize(i, m, d, rng)
                rest = ih.rest_position(self.spec, scale)
                r = self.spec.radius * scale
                q, ok = ih.sample_grasp(m, d, self.idx, self.grasp, rest, r, rng, upright=upright, attempts=4)
                if ok:
                    break
            self.targets[i] = q
            self.q_grasp[i] = d.qpos[self.idx.hand_qpos]  # the settled grasp, not the squeezing targets
            self.rest[i] = rest
            self.radius[i] = self.spec.radius * scale
            self._views[i][5][:] = 0.0
            self._read(i)

    def _randomize(self, i: int, m: mujoco.MjModel, d: mujoco.MjData, rng: np.random.Generator) -> float:
        """Write one draw of the domain randomization into env ``i``'s model; returns the scale."""
        dr, b, idx = self.cfg.dr, self._base, self.idx
        s, mass = rng.uniform(*dr.scale), rng.uniform(*dr.mass)
        c = min(dr.com, self.spec.com_max)  # a 5 mm offset is plausible in an apple, not in a ping-pong ball
        fr, com = rng.uniform(*dr.friction), rng.uniform(-c, c, size=3)
        g = self._base.geoms
        m.geom_size[g] = b.size * s
        m.geom_pos[g] = b.pos * s
        m.geom_rbound[g] = b.rbound * s
        m.geom_aabb[g] = b.aabb * s
        m.bvh_aabb[b.bvh] = b.bvh_aabb * s
        m.geom_friction[g] = b.friction * fr
        m.body_mass[idx.obj_body] = b.mass * mass
        m.body_inertia[idx.obj_body] = b.inertia * mass * s * s
        m.body_ipos[idx.obj_body] = com
        tilt, az = rng.uniform(0.0, dr.gravity_tilt), rng.uniform(-np.pi, np.pi)
        gdir = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
        m.opt.gravity[:] = rng.uniform(*dr.gravity) * gdir
        kp = b.kp * rng.uniform(*dr.kp, size=NUM_ACTIONS)
        m.actuator_gainprm[:, 0] = kp
        m.actuator_biasprm[:, 1] = -kp
        m.actuator_biasprm[:, 2] = b.kv * rng.uniform(*dr.kv, size=NUM_ACTIONS)
        mujoco.mj_setConst(m, d)
        self.dr[i] = (mass, *com, fr, s)
        return float(s)

    def _perturb(self) -> None:
        p = self.cfg.perturb
        if p.force <= 0 and p.torque <= 0:
            return
        every = max(1, round(p.interval_s / self.dt))
        due = self.episode_length_buf % every == 0
        if not due.any():
            return
        n = int(due.sum())
        on = self._rng.uniform(size=n) < p.prob
        f = _unit(self._rng.normal(size=(n, 3))) * self._rng.uniform(0, 1, (n, 1))
        t = _unit(self._rng.normal(size=(n, 3))) * self._rng.uniform(0, 1, (n, 1))
        mg = self.dr[due, :1] * self.spec.mass * 9.81
        r = self.radius[due, None]
        self.wrench[due] = np.concatenate([f * p.force * mg, t * p.torque * mg * r], 1) * on[:, None]

    def _push_history(self) -> None:
        cur = np.concatenate([self._unscale(self.q), self._unscale(self.targets)], 1)
        self.hist = np.concatenate([cur[:, None, :], self.hist[:, :-1]], 1)

    def _unscale(self, q: np.ndarray) -> np.ndarray:
        return 2.0 * (q - self.q_lo) / (self.q_hi - self.q_lo) - 1.0

    def _episode_stats(self, done: np.ndarray, drop: np.ndarray) -> dict[str, float]:
        secs = np.maximum(self.episode_length_buf[done], 1) * self.dt
        out = {f"Episode_Reward/{t}": float(np.mean(self.ep_sums[t][done] / secs)) for t in TERMS}
        out["Episode/rotation_rad"] = float(np.mean(self.rotation[done]))
        out["Episode/rotation_rad_per_s"] = float(np.mean(self.rotation[done] / secs))
        out["Episode/drop_rate"] = float(np.mean(drop[done]))
        out["Episode/length_s"] = float(np.mean(secs))
        return out


class _BaseParams:
    """Nominal model parameters that domain randomization scales from."""

    def __init__(self, m: mujoco.MjModel, idx: ih.InHandIndex) -> None:
        g = self.geoms = np.array(idx.obj_geoms)
        self.size, self.pos = m.geom_size[g].copy(), m.geom_pos[g].copy()
        self.rbound, self.aabb = m.geom_rbound[g].copy(), m.geom_aabb[g].copy()
        self.friction = m.geom_friction[g].copy()
        adr, num = int(m.body_bvhadr[idx.obj_body]), int(m.body_bvhnum[idx.obj_body])
        self.bvh = slice(max(adr, 0), max(adr, 0) + (num if adr >= 0 else 0))
        self.bvh_aabb = m.bvh_aabb[self.bvh].copy()
        self.mass = float(m.body_mass[idx.obj_body])
        self.inertia = m.body_inertia[idx.obj_body].copy()
        self.kp = m.actuator_gainprm[:, 0].copy()
        self.kv = m.actuator_biasprm[:, 2].copy()


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate ``[N, 3]`` vectors by ``[N, 4]`` (w, x, y, z) quaternions."""
    w, u = quat[:, :1], quat[:, 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)
