"""Hand-held-scan camera paths through the synthetic scenes: camera-to-world poses (OpenCV camera
axes: x right, y down, z forward; world z up), smooth in position and direction, sweeping the walls.

The motion is set per fragment, so every preset gets fragments alike: about 0.6 m of path per
fragment (``walk``), a sideways sweep every 2-4 fragments, a pitch cycle every 1.5-4 fragments. Rooms and halls:
loops around the room at 1.1-1.3 m from the walls (about two loops for 40 fragments), looking
outwards and sweeping +-75 degrees sideways and up/down, so walls are seen from several places and
fragments far apart along the path overlap. Corridors: walking up and down the corridor, looking from
one side wall to the other, turning round gradually over ``TURN_LENGTH`` of path at each end.
"""

from __future__ import annotations

import numpy as np

from coff.data.synthetic.scenes import Scene

# Metres of path over which a corridor walk turns round at an end, half before it and half after. A
# reversal from one frame to the next (generator version 1) left the frames after it looking away
# from the fragment's TSDF volume, in front of its first frame: fragments starting there were empty.
TURN_LENGTH = 1.2


def smooth_signal(rng: np.random.Generator, x: np.ndarray, cycles: tuple[float, float], terms: int = 3) -> np.ndarray:
    """A smooth random signal in about [-1, 1] over ``x`` in [0, 1]: ``terms`` sinusoids of
    ``cycles[0]..cycles[1]`` periods over the whole range, random phases."""
    freqs = rng.uniform(*cycles, size=terms)
    phases = rng.uniform(0, 2 * np.pi, size=terms)
    amps = rng.uniform(0.5, 1.0, size=terms)
    signal = sum(a * np.sin(2 * np.pi * f * x + p) for a, f, p in zip(amps, freqs, phases))
    return signal / amps.sum()


def half_turns(legs: np.ndarray, window: float) -> np.ndarray:
    """How far a corridor walk has turned round, in half turns, after walking ``legs`` corridor
    lengths: a smoothstep over ``legs`` in ``k -+ window / 2`` around each end ``k = 1, 2, ...``, so
    the camera turns gradually at the ends; an exact integer between the turns."""
    ends = np.arange(1, np.ceil(legs.max() + window) + 1)
    t = np.clip((legs[:, None] - ends + window / 2) / window, 0.0, 1.0)
    return (t * t * (3 - 2 * t)).sum(1)


def camera_pose(position: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking along (yaw, pitch) (radians; pitch > 0 up),
    rolled by ``roll`` about the viewing direction."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], 1)
    pose[:3, 3] = position
    return pose


def make_trajectory(scene: Scene, fragments: int, frames_per_fragment: int, rng: np.random.Generator,
                    walk: float = 0.6) -> np.ndarray:
    """(fragments * frames_per_fragment, 4, 4) camera-to-world poses through ``scene``, walking about
    ``walk`` metres (+-0.1) per fragment."""
    frames = fragments * frames_per_fragment
    x = np.linspace(0.0, 1.0, frames)
    w, d, h = scene.layout["size"]
    path = fragments * rng.uniform(walk - 0.1, walk + 0.1)  # metres walked
    height = 1.45 + 0.15 * smooth_signal(rng, x, (fragments / 12, fragments / 4)) * min(1.0, (h - 1.7) / 0.8)
    pitch = -0.25 + 0.35 * smooth_signal(rng, x, (fragments / 4, fragments / 1.5))
    roll = 0.05 * smooth_signal(rng, x, (fragments / 6, fragments / 2))
    sweep = smooth_signal(rng, x, (fragments / 4, fragments / 2))
    wobble = 0.12 * np.stack([smooth_signal(rng, x, (fragments / 6, fragments / 2)) for _ in range(2)], 1)
    if scene.kind == "corridor":
        margin = 1.0
        legs = path / (w - 2 * margin) * x + rng.uniform(0, 0.2)  # corridor lengths walked
        phase = legs % 2.0
        along = np.where(phase < 1.0, phase, 2.0 - phase)
        heading = np.pi * (half_turns(legs, TURN_LENGTH / (w - 2 * margin)) % 2.0)
        positions = np.stack([margin + along * (w - 2 * margin), np.full(frames, d / 2), height], 1)
        positions[:, 1] += 0.6 * wobble[:, 1] * (d / 2 - 0.5)
        yaw = heading + 1.4 * sweep
    else:
        margin = 1.1 if scene.kind == "room" else 1.3
        a, b = max(w / 2 - margin, 0.3), max(d / 2 - margin, 0.3)
        circumference = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
        theta = rng.uniform(0, 2 * np.pi) + 2 * np.pi * path / circumference * x
        positions = np.stack([w / 2 + a * np.cos(theta), d / 2 + b * np.sin(theta), height], 1)
        positions[:, :2] += wobble
        outward = np.arctan2(b * np.sin(theta), a * np.cos(theta))
        yaw = outward + 1.3 * sweep
    return np.stack([camera_pose(p, y, pt, r) for p, y, pt, r in zip(positions, yaw, pitch, roll)])


def exposure_curve(rng: np.random.Generator, fragments: int, frames_per_fragment: int) -> np.ndarray:
    """Per-frame exposure factors (auto-exposure drift, about 0.85-1.18, a cycle every 1-4 fragments)."""
    x = np.linspace(0.0, 1.0, fragments * frames_per_fragment)
    return np.exp(0.12 * smooth_signal(rng, x, (fragments / 4, fragments)))
