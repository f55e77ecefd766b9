"""Writes the seed corpus of the decode_validate fuzz target (committed; re-run after changing
the proto). Needs the Python client installed: pip install ./clients/python"""

import struct
from pathlib import Path

import torqued
from torqued.v1 import control_pb2 as pb

OUT = Path(__file__).resolve().parent / "corpus" / "decode_validate"


def frames(*msgs) -> bytes:
    out = b""
    for m in msgs:
        b = m.SerializeToString()
        out += struct.pack("<H", len(b)) + b
    return out


def state(seq, t, q=(0.01, 0.0, 0.0, 0.0), qd=(0.0,) * 4):
    return pb.ControlRequest(state=pb.StateSample(seq=seq, t_s=t, q_rad=list(q), qd_rad_s=list(qd)))


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    sine = torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25)
    way = torqued.waypoints([(0.1, [0.0] * 4), (0.5, [0.2, -0.1, 0.3, 0.0])])
    jerk = torqued.minimum_jerk([0.0] * 4, [0.1] * 4, 0.0, 1.0)
    seeds = {
        "states": frames(state(0, 0.0), state(1, 0.001), state(2, 0.002), state(3, 0.005)),
        "replace_then_states": frames(
            state(0, 0.0), pb.ControlRequest(trajectory=pb.TrajectoryUpdate(
                trajectory=sine, mode=pb.UPDATE_MODE_REPLACE)), state(1, 0.001)),
        "splice_waypoints": frames(
            state(0, 0.0), pb.ControlRequest(trajectory=pb.TrajectoryUpdate(
                trajectory=way, mode=pb.UPDATE_MODE_SPLICE, splice_at_s=0.01, blend_s=0.05)),
            *[state(k, k * 0.001) for k in range(1, 20)]),
        "minimum_jerk": frames(pb.ControlRequest(trajectory=pb.TrajectoryUpdate(
            trajectory=jerk, mode=pb.UPDATE_MODE_REPLACE)), state(0, 0.0)),
        "bad_values": frames(state(0, 0.0, q=(float("nan"), 0, 0, 0)), state(1, -1.0),
                             state(2, 0.001, q=(0.0,) * 3), state(3, 0.001, qd=(1e300, 0, 0, 0))),
        "create_session": pb.CreateSessionRequest(
            model=pb.ArmModelSpec(preset="paper-arm"),
            controller=pb.ControllerSpec(kind=pb.CONTROLLER_KIND_DFONTSM_STA, preset="paper-sim"),
            control_period_s=0.001, velocity_source=pb.VELOCITY_SOURCE_ESTIMATED,
            torque_limits_nm=[50, 50, 20, 20], initial_trajectory=sine).SerializeToString(),
    }
    for name, data in seeds.items():
        (OUT / name).write_bytes(data)


if __name__ == "__main__":
    main()
