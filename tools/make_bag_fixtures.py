#!/usr/bin/env python3
"""Writes the container fixtures of tests/fixtures/bags/ with an independent writer.

Input: an MCAP log lidarcam wrote, e.g.

    lidarcam sim drive --rig calib/kobuki-two-rplidar.toml --seconds 8 --fps 2 --seed 7 \
        --out /tmp/drive.mcap
    python3 tools/make_bag_fixtures.py /tmp/drive.mcap tests/fixtures/bags

The camera frames are re-encoded from PNG to JPEG (format "jpeg", as usb_cam records them) and
the simulator's own topics (`/sim/...`) are dropped, as a robot's bag would not have them. The
other messages keep their CDR bytes. Then the Python `rosbags` library (not lidarcam) writes the
same messages as:

- `drive.mcap`: a bare MCAP file with zstd chunks, the reference the others are compared with;
- `humble-sqlite3/`: a rosbag2 directory in ROS 2 Humble's layout (metadata.yaml version 5, a
  sqlite3 `*.db3` with only the `topics` and `messages` tables); its `.db3` alone is the bare
  sqlite3 fixture;
- `mcap-split/`: a rosbag2 directory with MCAP storage (zstd chunks), split into two files;
- `sqlite3-zstd-file/`, `mcap-zstd-message/`: rosbag2 compression (`zstd`) in `file` and
  `message` mode;
- `drive-lz4.bag`, `drive-bz2.bag`: ROS 1 bags with lz4 and bz2 chunks (rosbag record --lz4 / -j).

rosbags writes metadata version 8 or 9 only; the Humble layout is made from its output with
Python's sqlite3 (drop the newer tables and column) and a version 5 metadata.yaml.

Needs: pip install rosbags opencv-python-headless numpy
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import tempfile
from pathlib import Path

import cv2
import numpy as np
from ruamel.yaml import YAML
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import Reader as Ros2Reader
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
# rosbags' Noetic store lacks tf2_msgs; its definition, as tf2_msgs/msg/TFMessage.msg has it.
ROS1.register(get_types_from_msg('geometry_msgs/TransformStamped[] transforms',
                                 'tf2_msgs/msg/TFMessage'))
IMAGE_TYPE = 'sensor_msgs/msg/CompressedImage'
JPEG_QUALITY = 85


def read_source(path: Path) -> list[tuple[str, str, int, bytes]]:
    """(topic, type, log time ns, CDR bytes) of every message, frames re-encoded as JPEG."""
    out = []
    with Ros2Reader(path) as reader:
        conns = [c for c in reader.connections if not c.topic.startswith('/sim/')]
        for conn, t, data in reader.messages(connections=conns):
            data = bytes(data)
            if conn.msgtype == IMAGE_TYPE:
                msg = ROS2.deserialize_cdr(data, IMAGE_TYPE)
                img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                ok, jpeg = cv2.imencode('.jpg', img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                assert ok
                jmsg = ROS2.types[IMAGE_TYPE](header=msg.header, format='jpeg',
                                              data=np.frombuffer(jpeg.tobytes(), np.uint8))
                data = bytes(ROS2.serialize_cdr(jmsg, IMAGE_TYPE))
            out.append((conn.topic, conn.msgtype, t, data))
    out.sort(key=lambda m: m[2])
    return out


def write_rosbag2(path: Path, msgs, storage: StoragePlugin, compression=CompressionMode.NONE):
    writer = Ros2Writer(path, version=8, storage_plugin=storage)
    if compression != CompressionMode.NONE:
        writer.set_compression(compression, CompressionFormat.ZSTD)
    with writer:
        conns = {}
        for topic, msgtype, t, data in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ROS2)
            writer.write(conns[topic], t, data)


def yaml_load(path: Path):
    return YAML(typ='safe').load(path.read_text())


def yaml_dump(doc, path: Path):
    yaml = YAML(typ='safe')
    yaml.default_flow_style = False
    with path.open('w') as f:
        yaml.dump(doc, f)


def to_humble(bag: Path):
    """rosbags' version 8 sqlite3 bag rewritten in Humble's layout (metadata version 5).

    The database is written anew in the order rosbag2 creates it (the topics table first, so
    its page is near the start of the file, then the messages), with Python's sqlite3.
    """
    (db,) = bag.glob('*.db3')
    src = db.with_suffix('.rosbags')
    db.rename(src)
    con = sqlite3.connect(db)
    con.executescript(f"""
        CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
            serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
        CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
            timestamp INTEGER NOT NULL, data BLOB NOT NULL);
        CREATE INDEX timestamp_idx ON messages (timestamp ASC);
        ATTACH DATABASE '{src}' AS src;
        INSERT INTO topics SELECT id, name, type, serialization_format, offered_qos_profiles
            FROM src.topics ORDER BY id;
        INSERT INTO messages SELECT id, topic_id, timestamp, data FROM src.messages ORDER BY id;
    """)
    con.commit()
    con.close()
    src.unlink()
    meta_path = bag / 'metadata.yaml'
    doc = yaml_load(meta_path)
    info = doc['rosbag2_bagfile_information']
    info['version'] = 5
    for key in ('custom_data', 'ros_distro'):
        info.pop(key, None)
    for t in info['topics_with_message_count']:
        t['topic_metadata'].pop('type_description_hash', None)
    yaml_dump(doc, meta_path)


def write_split(path: Path, msgs, storage: StoragePlugin, compression: CompressionMode):
    """A bag split in two files, as `ros2 bag record --max-bag-duration` leaves it."""
    half = len(msgs) // 2
    parts = [msgs[:half], msgs[half:]]
    path.mkdir()
    infos = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, part in enumerate(parts):
            sub = Path(tmp) / f'part{i}'
            write_rosbag2(sub, part, storage, compression)
            info = yaml_load(sub / 'metadata.yaml')['rosbag2_bagfile_information']
            (src,) = info['relative_file_paths']
            name = f'{path.name}_{i}{Path(src).suffix}'
            shutil.move(sub / src, path / name)
            info['relative_file_paths'] = [name]
            info['files'][0]['path'] = name
            infos.append(info)
    merged = dict(infos[0])
    merged['relative_file_paths'] = [i['relative_file_paths'][0] for i in infos]
    merged['files'] = [i['files'][0] for i in infos]
    merged['message_count'] = sum(i['message_count'] for i in infos)
    start = min(i['starting_time']['nanoseconds_since_epoch'] for i in infos)
    end = max(i['starting_time']['nanoseconds_since_epoch'] + i['duration']['nanoseconds']
              for i in infos)
    merged['starting_time'] = {'nanoseconds_since_epoch': start}
    merged['duration'] = {'nanoseconds': end - start}
    counts = {}
    for i in infos:
        for t in i['topics_with_message_count']:
            name = t['topic_metadata']['name']
            if name in counts:
                counts[name]['message_count'] += t['message_count']
            else:
                counts[name] = dict(t)
    merged['topics_with_message_count'] = list(counts.values())
    yaml_dump({'rosbag2_bagfile_information': merged}, path / 'metadata.yaml')


def write_ros1(path: Path, msgs, compression: Ros1Writer.CompressionFormat):
    writer = Ros1Writer(path)
    writer.set_compression(compression)
    # Several chunks (rosbags' default holds 1 MiB, this whole drive): a bag cut short then
    # still has complete chunks to read.
    writer.chunk_threshold = 256 * 1024
    with writer:
        conns = {}
        for topic, msgtype, t, data in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ROS1)
            writer.write(conns[topic], t, bytes(ROS2.cdr_to_ros1(data, msgtype)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('source', type=Path, help='an MCAP log lidarcam wrote')
    ap.add_argument('out', type=Path, help='the fixture folder (replaced)')
    args = ap.parse_args()
    msgs = read_source(args.source)
    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)

    with tempfile.TemporaryDirectory() as tmp:
        ref = Path(tmp) / 'ref'
        write_rosbag2(ref, msgs, StoragePlugin.MCAP, CompressionMode.STORAGE)
        (mcap,) = ref.glob('*.mcap')
        shutil.move(mcap, out / 'drive.mcap')

    write_rosbag2(out / 'humble-sqlite3', msgs, StoragePlugin.SQLITE3)
    to_humble(out / 'humble-sqlite3')
    write_split(out / 'mcap-split', msgs, StoragePlugin.MCAP, CompressionMode.STORAGE)
    write_rosbag2(out / 'sqlite3-zstd-file', msgs, StoragePlugin.SQLITE3, CompressionMode.FILE)
    write_rosbag2(out / 'mcap-zstd-message', msgs, StoragePlugin.MCAP, CompressionMode.MESSAGE)
    write_ros1(out / 'drive-lz4.bag', msgs, Ros1Writer.CompressionFormat.LZ4)
    write_ros1(out / 'drive-bz2.bag', msgs, Ros1Writer.CompressionFormat.BZ2)

    total = sum(f.stat().st_size for f in out.rglob('*') if f.is_file())
    print(f'{len(msgs)} messages; wrote {total / 1e6:.2f} MB under {out}')


if __name__ == '__main__':
    main()
