"""The one boundary where SUMO's conventions end and the model's begin.

SUMO reports a vehicle's position as the centre of its *front bumper* in network coordinates (m)
and its heading as *degrees clockwise from north* (`getAngle`). The model sees box centres and yaw
in radians counter-clockwise from +x, in the scene frame (network coordinates minus an origin).
Everything here is vectorised over vehicles: arrays `[A]`, `[A, 2]`.
"""

from __future__ import annotations

import numpy as np


def sumo_angle_to_yaw(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO angle [A] (deg, clockwise from north) -> yaw [A] (rad, counter-clockwise from +x, in (-pi, pi])."""
    yaw = np.deg2rad(90.0 - np.asarray(angle_deg, dtype=np.float64))
    return wrap_angle(yaw)


def yaw_to_sumo_angle(yaw: np.ndarray) -> np.ndarray:
    """yaw [A] (rad, counter-clockwise from +x) -> SUMO angle [A] (deg, clockwise from north, in [0, 360))."""
    return np.mod(90.0 - np.rad2deg(np.asarray(yaw, dtype=np.float64)), 360.0)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians into (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a), 2.0 * np.pi)


def unit_heading(yaw: np.ndarray) -> np.ndarray:
    """Unit vectors [A, 2] of the headings `yaw` [A] (rad, counter-clockwise from +x)."""
    out = np.empty((len(yaw), 2))
    np.cos(yaw, out=out[:, 0])
    np.sin(yaw, out=out[:, 1])
    return out


def front_to_centre(front_xy: np.ndarray, yaw: np.ndarray, length: np.ndarray,
                    heading: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Front-bumper centre [A, 2] (m) -> box centre [A, 2] (m), same frame; yaw [A] rad, length [A] m;
    `heading` [A, 2]: `unit_heading(yaw)`, where the caller has it."""
    heading = unit_heading(yaw) if heading is None else heading
    return np.asarray(front_xy) - heading * (0.5 * np.asarray(length))[..., None]


def centre_to_front(centre_xy: np.ndarray, yaw: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Box centre [A, 2] (m) -> front-bumper centre [A, 2] (m), same frame."""
    return np.asarray(centre_xy) + unit_heading(yaw) * (0.5 * np.asarray(length))[..., None]


def to_scene(net_xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Network coordinates [..., 2] (m, float64) -> scene frame [..., 2] (m, float32)."""
    return (np.asarray(net_xy, dtype=np.float64) - origin).astype(np.float32)


def to_net(scene_xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Scene frame [..., 2] (m) -> network coordinates [..., 2] (m, float64)."""
    return np.asarray(scene_xy, dtype=np.float64) + origin


# SUMO vehicle classes -> model AgentType index (model/scene.py: PASSENGER, TRUCK_BUS, MOTORCYCLE,
# BICYCLE, PEDESTRIAN). Anything unknown is treated as a passenger car.
VCLASS_TO_AGENT_TYPE = {
    "passenger": 0, "private": 0, "taxi": 0, "evehicle": 0, "emergency": 0, "authority": 0,
    "army": 0, "vip": 0, "custom1": 0, "custom2": 0, "delivery": 1, "truck": 1, "trailer": 1,
    "bus": 1, "coach": 1, "tram": 1, "rail_urban": 1, "motorcycle": 2, "moped": 2,
    "bicycle": 3, "scooter": 3, "pedestrian": 4,
}  # fmt: skip


def vclass_to_agent_type(vclass: str) -> int:
    return VCLASS_TO_AGENT_TYPE.get(vclass, 0)


# Signal characters of SUMO's link state strings -> model SignalState (0 off, 1 red, 2 yellow, 3 green).
_SIGNAL_LUT = np.zeros(256, dtype=np.int64)
for _c, _v in {"r": 1, "s": 1, "u": 2, "y": 2, "Y": 2, "g": 3, "G": 3, "o": 0, "O": 0}.items():
    _SIGNAL_LUT[ord(_c)] = _v
_SIGNAL_LUT.flags.writeable = False


def signal_chars_to_state(chars: str) -> np.ndarray:
    """A string of SUMO link-state characters [S] -> SignalState indices [S] (i64), one lookup."""
    return _SIGNAL_LUT[np.frombuffer(chars.encode("ascii"), dtype=np.uint8)]
