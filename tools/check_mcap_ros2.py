#!/usr/bin/env python3
"""Independent check that a lidarcam MCAP log follows the ROS 2 conventions.

Reads the log with Foxglove's own Python packages (`pip install mcap mcap-ros2-support`):
the `ros2msg` schemas are parsed and every CDR message decoded by their code, not ours.
Prints one line per topic and exits non-zero on any failure.

    python3 tools/check_mcap_ros2.py LOG.mcap
"""
import math
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main(path):
    counts = Counter()
    firsts = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2", f"profile {header.profile!r}"
        summary = reader.get_summary()
        for ch in summary.channels.values():
            if ch.message_encoding == "cdr":
                assert "offered_qos_profiles" in ch.metadata, ch.topic
                assert summary.schemas[ch.schema_id].encoding == "ros2msg", ch.topic
        for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=[c.topic for c in summary.channels.values() if c.message_encoding == "cdr"]
        ):
            counts[(channel.topic, schema.name)] += 1
            firsts.setdefault(channel.topic, decoded)
    for (topic, name), n in sorted(counts.items()):
        print(f"{topic:32} {name:32} {n}")
    for topic, msg in firsts.items():
        if hasattr(msg, "ranges"):
            n = len(msg.ranges)
            span = msg.angle_max - msg.angle_min
            assert n > 1 and math.isclose(span, msg.angle_increment * (n - 1), rel_tol=1e-4), topic
            assert msg.header.frame_id, topic
            print(f"{topic}: {n} rays, frame {msg.header.frame_id}, stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}")
        if hasattr(msg, "transforms"):
            for t in msg.transforms:
                q = t.transform.rotation
                assert abs(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w - 1) < 1e-6
            print(f"{topic}: {[t.child_frame_id for t in msg.transforms]}")
    assert counts, "no messages decoded"
    print("ok: every message decoded by mcap-ros2-support")


if __name__ == "__main__":
    main(sys.argv[1])
