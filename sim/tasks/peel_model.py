"""The peel of ``apple_peeling`` (DESIGN §11): a ring of surface patches, bookkept over the sim's contacts.

The ring is a band of the apple's surface between two heights in the apple's own frame (z up through the
stem), cut into equal azimuth bins, one patch each. A blade contact peels into the patch under it when its
normal force lies inside ``[force_min, force_max]`` and the blade slides along the surface (the contact
point's velocity relative to the apple, with the normal part taken out) at ``speed_min`` or faster; the
patch comes off once the blade has slid ``cut_length`` over it that way. Nothing in the model is a geom:
the sim only supplies contacts (:func:`blade_contacts`), and the patches are the task's own state.

PCR (the paper's Peel Completion Ratio) is the peeled fraction of the ring, exact and floored to 25 % steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class PeelConfig:
    """The ring and the cutting window.

    Attributes:
        patches: azimuth bins of the ring.
        z_lo, z_hi: the band's heights above the apple body's origin, m, in its own frame.
        force_min, force_max: the normal force window of a cutting contact, N.
        speed_min: least tangential blade speed of a cutting contact, m/s.
        cut_length: blade travel inside the window a patch needs before it comes off, m.
    """

    patches: int = 8
    z_lo: float = 0.008
    z_hi: float = 0.034
    force_min: float = 0.5
    force_max: float = 12.0
    speed_min: float = 0.01
    cut_length: float = 0.004


@dataclass(frozen=True)
class BladeContact:
    """One blade-on-apple contact, in the apple's frame.

    Attributes:
        pos: ``[3]`` contact point relative to the apple body, apple frame, m.
        normal_force: N (>= 0).
        tangential_speed: blade speed along the surface relative to the apple, m/s.
    """

    pos: np.ndarray
    normal_force: float
    tangential_speed: float


class PeelRing:
    """The ring's patches and what has been cut into each."""

    def __init__(self, cfg: PeelConfig | None = None) -> None:
        self.cfg = cfg or PeelConfig()
        self.cut = np.zeros(self.cfg.patches)
        """Blade travel inside the window per patch so far, m."""

    def reset(self) -> None:
        self.cut[:] = 0.0

    def patch_of(self, pos: np.ndarray) -> int | None:
        """The patch under apple-frame point ``pos``, or None outside the band."""
        if not self.cfg.z_lo <= pos[2] <= self.cfg.z_hi:
            return None
        azimuth = np.arctan2(pos[1], pos[0]) % (2 * np.pi)
        return int(azimuth / (2 * np.pi) * self.cfg.patches) % self.cfg.patches

    def cutting(self, c: BladeContact) -> bool:
        """Whether contact ``c`` cuts: force inside the window and the blade sliding fast enough."""
        cfg = self.cfg
        return cfg.force_min <= c.normal_force <= cfg.force_max and c.tangential_speed >= cfg.speed_min

    def observe(self, contacts: list[BladeContact], dt: float) -> list[int]:
        """Add one tick (``dt`` s) of blade contacts; returns the patches that came off in it."""
        before = self.peeled.copy()
        for c in contacts:
            k = self.patch_of(c.pos)
            if k is not None and self.cutting(c):
                self.cut[k] += c.tangential_speed * dt
        return [int(k) for k in np.flatnonzero(self.peeled & ~before)]

    @property
    def peeled(self) -> np.ndarray:
        """``[patches]`` bool: which patches are off."""
        return self.cut >= self.cfg.cut_length

    def pcr(self) -> float:
        """The peeled fraction of the ring, in ``[0, 1]``."""
        return float(self.peeled.mean())

    def complete(self) -> bool:
        return bool(self.peeled.all())


def pcr_25(pcr: float) -> float:
    """PCR floored to the paper's 25 % steps: 0, 0.25, 0.5, 0.75 or 1."""
    return float(np.floor(pcr * 4 + 1e-9) / 4)


def _point_velocity(m: mujoco.MjModel, d: mujoco.MjData, body: int, point: np.ndarray) -> np.ndarray:
    """``[3]`` world velocity of the point ``point`` (world) moving with ``body``."""
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)  # [rot, lin] at the body's CoM
    return vel[3:] + np.cross(vel[:3], point - d.xipos[body])


def blade_contacts(m: mujoco.MjModel, d: mujoco.MjData, blade: int, apple_body: int) -> list[BladeContact]:
    """The blade geom's contacts with any geom of ``apple_body``, in the apple's frame."""
    out: list[BladeContact] = []
    blade_body = int(m.geom_bodyid[blade])
    rot, origin = d.xmat[apple_body].reshape(3, 3), d.xpos[apple_body]
    wrench = np.zeros(6)
    for i in range(d.ncon):
        con = d.contact[i]
        g1, g2 = int(con.geom1), int(con.geom2)
        if blade not in (g1, g2) or apple_body not in (m.geom_bodyid[g1], m.geom_bodyid[g2]):
            continue
        mujoco.mj_contactForce(m, d, i, wrench)
        normal = con.frame[:3]
        rel = _point_velocity(m, d, blade_body, con.pos) - _point_velocity(m, d, apple_body, con.pos)
        tangential = rel - (rel @ normal) * normal
        out.append(BladeContact(rot.T @ (con.pos - origin), abs(float(wrench[0])), float(np.linalg.norm(tangential))))
    return out
