"""`pomona ros-node` in a real ROS 1 graph against the same frames through the pipeline in-process.

One run: synthetic RGB-D scenes are written, then

1. **in-process**: ``Pipeline(load_predictor(model)).process(frame)`` per frame (what ``pomona
   predict`` does per frame), after one warm-up frame;
2. **the node**: a ``rosmaster`` on a free localhost port, ``python -m pomona.ros`` as its own
   process, and this process publishing the frames as the RealSense driver does (rgb8 colour,
   16UC1 aligned depth, CameraInfo) and subscribing to the node's JSON record:

   - *latency*: one frame at a time, publish -> the record arrives here (end to end: encoding,
     two ROS transports, decoding, the pipeline, publishing), each followed by the same frame
     in-process (interleaved, so both see the same load), ``--repeats`` passes over the frames;
     and the node's own stages from ``/diagnostics`` (``delay`` = pair arrival -> outputs published);
   - *throughput*: frames published at ``--rate`` for ``--seconds``: records per second and the
     frames the node dropped while busy (it keeps only the newest).

The node's overhead on top of inference is the end-to-end latency minus the in-process time.
Both sides use ``--threads`` torch threads and the same model and inference path.

    python benchmarks/bench_ros_node.py [--model builtin] [--frames 3] [--size 640x480] [--repeats 3]
                                        [--rate 30] [--seconds 5] [--threads 1] [--json]

Needs the Debian ROS 1 packages (see README, "On a robot: ROS").
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List

SRC = Path(__file__).resolve().parents[1] / "src"
NS = "/bench"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise SystemExit(f"bench_ros_node: timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.005)


def _pipeline(model: str, warm_up):
    from pomona.pipeline import Pipeline, load_predictor

    pipeline = Pipeline(load_predictor(model))
    pipeline.process(warm_up)  # first-call allocations, lazy imports
    return pipeline


def _time_ms(fn) -> float:
    start = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - start)


def _topics() -> Dict[str, str]:
    return {"color_topic": f"{NS}/camera/color/image_raw",
            "depth_topic": f"{NS}/camera/aligned_depth_to_color/image_raw",
            "info_topic": f"{NS}/camera/color/camera_info"}


def _diagnostics(messages) -> Dict[str, str]:
    for message in reversed(messages):
        for status in message.status:
            if status.hardware_id == "/pomona_bench":
                return {kv.key: kv.value for kv in status.values}
    return {}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="builtin", help="checkpoint or 'builtin'")
    parser.add_argument("--frames", type=int, default=3, help="synthetic scenes")
    parser.add_argument("--size", default="640x480", help="frame size WxH")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the frames (latency)")
    parser.add_argument("--rate", type=float, default=30.0, help="publish rate of the throughput run, Hz")
    parser.add_argument("--seconds", type=float, default=5.0, help="length of the throughput run")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, both sides")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from pomona.data.synthetic import parse_size, write_synthetic
    from pomona.pipeline import iter_input_frames
    from pomona.ros.replay import FramePublisher
    from pomona.ros.rospy_node import RosUnavailableError, import_ros1

    try:
        ros = import_ros1()
    except RosUnavailableError as exc:
        print(f"bench_ros_node: {exc}", file=sys.stderr)
        return 2
    import rosgraph

    work = Path(tempfile.mkdtemp(prefix="bench_ros_node_"))
    processes: List[subprocess.Popen] = []
    try:
        write_synthetic(work / "scenes", num=args.frames, seed=0, size=parse_size(args.size))
        frames = [item.frame for item in iter_input_frames([work / "scenes" / "annotations.json"])]
        pipeline = _pipeline(args.model, frames[0])

        port = _free_port()
        env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_HOSTNAME="127.0.0.1",
                   ROS_HOME=str(work / "ros"), PYTHONPATH=str(SRC), OMP_NUM_THREADS=str(args.threads))
        os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_HOSTNAME", "ROS_HOME")})
        master_cmd = [shutil.which("rosmaster") or "rosmaster", "--core", "-p", str(port)]
        processes.append(subprocess.Popen(master_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        _wait(lambda: rosgraph.is_master_online(env["ROS_MASTER_URI"]), 60, "rosmaster")
        node_cmd = [sys.executable, "-m", "pomona.ros", "--model", args.model, "--threads", str(args.threads),
                    "--no-overlay", "--output-ns", f"{NS}/pomona", "--name", "pomona_bench", "--json"]
        for key, topic in _topics().items():
            node_cmd += ["--" + key.replace("_", "-"), topic]
        node = subprocess.Popen(node_cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        processes.append(node)

        rospy = ros.rospy
        rospy.init_node("bench_ros_node", anonymous=True, disable_signals=True)
        arrivals: Dict[Any, float] = {}
        diagnostics: List[Any] = []
        rospy.Subscriber(f"{NS}/pomona/picking_poses", ros.PoseArray,
                         lambda m: arrivals.setdefault((m.header.stamp.secs, m.header.stamp.nsecs), time.perf_counter()),
                         queue_size=100)
        rospy.Subscriber("/diagnostics", ros.DiagnosticArray, diagnostics.append, queue_size=100)
        publisher = FramePublisher(ros, _topics())
        _wait(lambda: publisher.wait_for_subscribers(1.0) or node.poll() is not None, 600, "the node to subscribe")
        if node.poll() is not None:
            raise SystemExit(f"bench_ros_node: the node exited: {node.stderr.read()[-2000:]}")
        while _diagnostics(diagnostics).get("camera_info", "0") == "0":  # before the first frame
            if node.poll() is not None:
                raise SystemExit(f"bench_ros_node: the node exited: {node.stderr.read()[-2000:]}")
            publisher.publish_info(frames[0].intrinsics)
            time.sleep(0.2)

        # latency: one frame at a time (the first is a warm-up), in-process and node interleaved so that
        # both see the same load on the machine; the overhead is the median of the paired differences
        in_process, end_to_end = [], []
        for i, frame in enumerate([frames[0]] + frames * args.repeats):
            start = time.perf_counter()
            header = publisher.publish(frame)
            key = (header.stamp.secs, header.stamp.nsecs)
            _wait(lambda: key in arrivals, 300, "a record")
            if i:
                end_to_end.append(1e3 * (arrivals[key] - start))
                in_process.append(_time_ms(lambda: pipeline.process(frame)))
        time.sleep(1.5)  # one more diagnostics message after the last frame
        stages = _diagnostics(diagnostics)

        # throughput: a camera faster than the model
        before = dict(stages)
        count_before = len(arrivals)
        period, sent, start = 1.0 / args.rate, 0, time.perf_counter()
        while time.perf_counter() - start < args.seconds:
            publisher.publish(frames[sent % len(frames)])
            sent += 1
            time.sleep(max(0.0, start + sent * period - time.perf_counter()))
        window = time.perf_counter() - start
        time.sleep(1.5)
        after = _diagnostics(diagnostics)
        received = len(arrivals) - count_before

        node.send_signal(signal.SIGINT)
        out, err = node.communicate(timeout=60)
        clean_exit = node.returncode == 0
    finally:
        for proc in reversed(processes):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
        shutil.rmtree(work, ignore_errors=True)

    median_in, median_e2e = statistics.median(in_process), statistics.median(end_to_end)
    result = {
        "frames": len(frames), "size": args.size, "model": args.model, "threads": args.threads,
        "in_process_ms": {"median": median_in, "min": min(in_process), "n": len(in_process)},
        "node_end_to_end_ms": {"median": median_e2e, "min": min(end_to_end), "n": len(end_to_end)},
        "node_overhead_ms": statistics.median(e - i for e, i in zip(end_to_end, in_process)),
        "node_stages_ms_mean": {k[: -len("_ms_mean")]: float(v) for k, v in stages.items() if k.endswith("_ms_mean")},
        "throughput": {"published_hz": sent / window, "records_per_s": received / window,
                       "in_process_fps": 1e3 / median_in,
                       "dropped": int(after.get("dropped", 0)) - int(before.get("dropped", 0))},
        "clean_sigint_exit": clean_exit,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    s = result["node_stages_ms_mean"]
    print(f"{len(frames)} synthetic {args.size} frame(s), model {args.model}, {args.threads} thread(s)")
    print(f"in-process Pipeline.process      median {median_in:8.1f} ms  (min {min(in_process):.1f}, n {len(in_process)})")
    print(f"node, publish -> record arrives  median {median_e2e:8.1f} ms  (min {min(end_to_end):.1f}, n {len(end_to_end)})")
    print(f"node overhead on top of inference        {result['node_overhead_ms']:8.1f} ms  (median of paired differences)")
    print("node stages (mean ms): " + ", ".join(f"{k} {s[k]:.1f}" for k in
                                                ("wait", "decode", "preprocess", "model", "postprocess", "localize",
                                                 "publish", "delay") if k in s))
    t = result["throughput"]
    print(f"throughput: published {t['published_hz']:.1f} Hz -> {t['records_per_s']:.2f} records/s "
          f"(in-process {t['in_process_fps']:.2f} frames/s), {t['dropped']} dropped while busy")
    print(f"SIGINT: {'clean exit' if clean_exit else 'exit status ' + str(node.returncode)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
