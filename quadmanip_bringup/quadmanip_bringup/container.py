"""A node container process: hosts any subset of the quadmanip nodes in one process (as a ROS 2
component container would), so that deployments differ only in how nodes are grouped.

    python -m quadmanip_bringup.container plant impedance dob ftrls reference -- --ros-args ...

Exit code: the plant's (0 when its scenario completes, 3 on a command timeout / command failsafe,
4 on a plant fault, e.g. a tumbled flight), 2 for a bad configuration (message on stderr, no traceback).
"""
from __future__ import annotations

import sys

NODES = ("plant", "impedance", "dob", "ftrls", "reference", "recorder")


def factory(name: str):
    if name == "plant":
        from quadmanip_sim.plant_node import PlantNode
        return lambda s: PlantNode(s)
    if name == "impedance":
        from quadmanip_control.impedance_node import ImpedanceNode
        return lambda s: ImpedanceNode(s)
    if name == "dob":
        from quadmanip_control.dob_node import DObNode
        return lambda s: DObNode(s)
    if name == "ftrls":
        from quadmanip_estimation.ftrls_node import FTRLSNode
        return lambda s: FTRLSNode(s)
    if name == "reference":
        from quadmanip_control.reference_node import ReferenceNode
        return lambda s: ReferenceNode(s)
    if name == "recorder":
        return _hosted_recorder
    raise ValueError(f"unknown node {name!r}; known: {', '.join(NODES)}")


def _hosted_recorder(_stopper):
    """The recorder in this process, in its own thread (``recorder_node.HostedRecorder``). Python
    switches between threads every ``sys.getswitchinterval()`` (5 ms by default) when both want to run;
    ``QUADMANIP_SWITCH_INTERVAL`` [s] shortens that, so the control loop does not wait for the GIL behind
    the recorder's writing for longer."""
    import os

    from quadmanip_ros.spin import OWN_LOOP_ATTR

    from .recorder_node import HostedRecorder, Recorder, RecorderConfigError
    interval = os.environ.get("QUADMANIP_SWITCH_INTERVAL")
    if interval:
        sys.setswitchinterval(float(interval))
    try:
        node = Recorder()
    except RecorderConfigError as exc:
        raise ValueError(str(exc)) from None
    setattr(node, OWN_LOOP_ATTR, HostedRecorder(node))
    return node


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = []
    while argv and argv[0] != "--ros-args" and argv[0] != "--":
        names.append(argv.pop(0))
    if argv and argv[0] == "--":
        argv.pop(0)
    from quadmanip_model.params import ParameterError
    from quadmanip_ros.spin import run_nodes
    try:
        factories = [factory(n) for n in names]
        print(f"CONTAINER_START {' '.join(names)}", flush=True)
        return run_nodes(factories, args=["quadmanip_container", *argv])
    except (ValueError, ParameterError) as exc:
        print(f"quadmanip container ({' '.join(names)}): {exc}", file=sys.stderr, flush=True)
        return 2
    except FloatingPointError as exc:   # the plant's state diverged (logged as FAULT by the plant node)
        print(f"quadmanip container ({' '.join(names)}): plant fault: {exc}", file=sys.stderr, flush=True)
        return 4


if __name__ == "__main__":
    sys.exit(main())
