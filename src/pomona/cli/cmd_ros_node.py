"""`pomona ros-node`: the picking node in a live ROS 1 graph (see pomona.ros)."""

from __future__ import annotations

import argparse

from pomona.cli._common import add_json_flag, emit
from pomona.errors import ConfigError

ORDER = 65


def register(subparsers) -> None:
    from pomona.ros.params import add_flags

    p = subparsers.add_parser(
        "ros-node",
        help="run as a ROS 1 node: RGB-D topics in, picking poses / markers / overlay / JSON out",
        description=(
            "Subscribe to colour, aligned depth and CameraInfo (defaults: the RealSense ROS driver), pair colour "
            "and depth by stamp, run the model on the newest pair (frames that arrive while it is busy are dropped "
            "and counted) and publish, with the input's frame id and stamp: ~picking_poses (geometry_msgs/PoseArray, "
            "pickable apples in picking order, +x along the approach), ~markers (visualization_msgs/MarkerArray), "
            "~overlay (sensor_msgs/Image), ~picking (std_msgs/String, the pomona.picking/1 JSON) and /diagnostics. "
            "Every option is also a ROS private parameter (_color_topic:=... or <param> in a launch file); a flag "
            "wins. Needs the ROS 1 Python packages (Debian: apt-get install python3-rospy python3-message-filters "
            "python3-sensor-msgs python3-geometry-msgs python3-visualization-msgs python3-diagnostic-msgs). "
            "Stops cleanly on Ctrl-C / SIGTERM."
        ),
    )
    add_flags(p)
    p.add_argument("--name", default="pomona", help="node name (default pomona; __name:= overrides it)")
    p.add_argument("ros_args", nargs="*", metavar="NAME:=VALUE",
                   help="ROS remappings and private parameters (_slop:=0.02); roslaunch adds __name:= / __log:=")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pomona.ros.params import PARAMS, build_process, node_config, resolve
    from pomona.ros.rospy_node import run_node

    odd = [a for a in args.ros_args if ":=" not in a]
    if odd:
        raise ConfigError(f"unexpected argument(s) {' '.join(odd)} (ROS arguments have the form NAME:=VALUE)")
    given = {p.name: getattr(args, p.name) for p in PARAMS}

    def build(get_param):
        values = resolve(given, get_param)
        return build_process(values), node_config(values)

    stats = run_node(build, list(args.ros_args), name=args.name)
    emit(args, stats, _text)
    return 0


def _text(stats) -> str:
    if "processed" not in stats:
        return f"pomona ros-node: {stats.get('state', 'stopped')}"
    stages = stats.get("stages", {})
    delay = stages.get("delay", {})
    line = (f"pomona ros-node: {stats['processed']} frame(s) processed, {stats['dropped']} dropped while busy, "
            f"{stats['synchronised']} synchronised")
    if delay:
        line += f"; input-to-output delay mean {delay['mean']:.1f} ms (max {delay['max']:.1f} ms)"
    if stats.get("skipped"):
        line += "; skipped " + ", ".join(f"{v} {k}" for k, v in sorted(stats["skipped"].items()))
    return line
