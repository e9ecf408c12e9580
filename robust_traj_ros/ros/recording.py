"""Record ROS 2 topics to an MCAP file that ``ros2 bag info`` and Foxglove read.

No rosbag2 is needed: the file is written with the PyPI packages ``mcap`` (and
read back in the tests with ``mcap-ros2-support``), following the MCAP ``ros2``
profile that rosbag2's own MCAP storage plugin writes:

* header profile ``ros2``;
* one schema per message type, named ``pkg/msg/Type``, encoding ``ros2msg``, whose
  data is the full ``.msg`` definition with every dependency appended after a line
  of 80 ``=`` and ``MSG: pkg/Type`` (rosbag2's concatenated format);
* one channel per topic, message encoding ``cdr``, ``offered_qos_profiles`` in the
  channel metadata;
* messages: the CDR bytes exactly as received (raw subscriptions; the same bytes
  :func:`rclpy.serialization.serialize_message` produces), ``log_time`` =
  ``publish_time`` = receive time on the recorder's clock (simulated time under
  ``use_sim_time``) plus ``time_offset_ns``: a recorder on simulated time passes the wall
  time at the start minus the simulated time at the start, so that the bag's times are
  dates (a player or Foxglove shows the day of the flight, not 1970); the offset is in the
  metadata's ``custom_data`` (``time_offset_ns``), the messages' own header stamps stay on
  the simulated clock;
* a ``rosbag2`` metadata record and a ``metadata.yaml`` next to the file as Jazzy's rosbag2
  writes them (metadata version 9: QoS policies by name, ``offered_qos_profiles`` a list in
  ``metadata.yaml`` and a YAML string in the channel metadata), so ``ros2 bag info <dir>``
  works on the directory.

An existing directory is refused (as ``ros2 bag record`` does) unless ``overwrite``, which
replaces the bag files of an earlier recording and refuses a directory holding anything
else. Topics are recorded under their resolved names (``/uav1/uav/state`` in a namespace).

The ``.msg`` text comes from the message packages' installed ``share/<pkg>/msg``
files (found through ``AMENT_PREFIX_PATH`` or the Python prefix); if a file is
missing, a definition is generated from the Python class's field list.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import yaml

from robust_traj_ros.core import atomic

__all__ = ["message_definition", "type_name", "McapRecorder", "TopicSpec", "qos_to_yaml",
           "qos_dict", "recorded_topics", "prepare_bag_directory", "METADATA_VERSION"]

#: The rosbag2 metadata version Jazzy writes.
METADATA_VERSION = 9

_SEPARATOR = "=" * 80
_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
    # IDL names used by get_fields_and_field_types()
    "boolean", "octet", "float", "double", "long", "short",
}
_IDL_TO_MSG = {"boolean": "bool", "octet": "byte", "float": "float32", "double": "float64"}


def type_name(msg_type) -> str:
    """``nav_msgs/msg/Odometry`` for the Python class of a message."""
    pkg = msg_type.__module__.split(".")[0]
    return f"{pkg}/msg/{msg_type.__name__}"


def _share_dirs(pkg: str) -> list[Path]:
    dirs = []
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / "share" / pkg)
    dirs.append(Path(sys.prefix) / "share" / pkg)
    try:
        mod = importlib.import_module(pkg)
        # wheels: <prefix>/lib/pythonX.Y/site-packages/<pkg>/__init__.py -> <prefix>/share/<pkg>
        dirs.append(Path(mod.__file__).resolve().parents[4] / "share" / pkg)
    except Exception:  # noqa: BLE001 - best effort
        pass
    return dirs


def _msg_file(pkg: str, name: str) -> Optional[Path]:
    for d in _share_dirs(pkg):
        p = d / "msg" / f"{name}.msg"
        if p.is_file():
            return p
    return None


def _load_class(pkg: str, name: str):
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _generated_definition(pkg: str, name: str) -> str:
    """Definition text from the Python class (fallback when no .msg file is installed)."""
    cls = _load_class(pkg, name)
    lines = []
    for fname, ftype in cls.get_fields_and_field_types().items():
        lines.append(f"{_idl_to_msg_type(ftype)} {fname}")
    return "\n".join(lines) + "\n"


def _idl_to_msg_type(t: str) -> str:
    if t.startswith("sequence<"):
        inner = t[len("sequence<"):-1]
        if "," in inner:
            base, bound = (s.strip() for s in inner.rsplit(",", 1))
            return f"{_idl_to_msg_type(base)}[<={bound}]"
        return f"{_idl_to_msg_type(inner)}[]"
    if t.endswith("]") and "[" in t:
        base, n = t[:-1].split("[", 1)
        return f"{_idl_to_msg_type(base)}[{n}]"
    if t.startswith("string<"):
        return f"string<={t[len('string<'):-1]}"
    return _IDL_TO_MSG.get(t, t)


def _dependencies(pkg: str, text: str) -> list[tuple[str, str]]:
    """(pkg, Type) of every non-primitive field type in a .msg text, in order."""
    deps = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        # constants (TYPE NAME=VALUE) are always of a primitive type: skipped below
        base = tokens[0].split("[", 1)[0].split("<=", 1)[0]
        if base in _PRIMITIVES:
            continue
        if base == "Header":
            dep = ("std_msgs", "Header")
        elif "/" in base:
            parts = base.split("/")
            dep = (parts[0], parts[-1])
        else:
            dep = (pkg, base)
        if dep not in deps:
            deps.append(dep)
    return deps


def message_definition(msg_type) -> str:
    """rosbag2-style concatenated ``ros2msg`` definition of a message class."""
    pkg = msg_type.__module__.split(".")[0]
    name = msg_type.__name__
    seen: set[tuple[str, str]] = {(pkg, name)}
    out: list[str] = []

    def text_of(p, n):
        f = _msg_file(p, n)
        return f.read_text() if f is not None else _generated_definition(p, n)

    main = text_of(pkg, name)
    out.append(main.rstrip("\n"))
    queue = _dependencies(pkg, main)
    while queue:
        dp, dn = queue.pop(0)
        if (dp, dn) in seen:
            continue
        seen.add((dp, dn))
        t = text_of(dp, dn)
        out.append(f"{_SEPARATOR}\nMSG: {dp}/{dn}\n{t.rstrip(chr(10))}")
        queue.extend(d for d in _dependencies(dp, t) if d not in seen)
    return "\n".join(out) + "\n"


def type_description_hash(msg_type) -> str:
    """RIHS01 hash of the type from the installed ``.json`` type description, or ''."""
    pkg = msg_type.__module__.split(".")[0]
    name = msg_type.__name__
    for d in _share_dirs(pkg):
        p = d / "msg" / f"{name}.json"
        if p.is_file():
            try:
                data = json.loads(p.read_text())
                for h in data.get("type_hashes", []):
                    if h.get("type_name") == f"{pkg}/msg/{name}":
                        return h.get("hash_string", "")
            except (OSError, ValueError):
                pass
    return ""


_MAX_DURATION = {"sec": 9223372036, "nsec": 854775807}
#: rmw's names of the QoS policies (rmw/qos_string_conversions.h), which version 9 writes
_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                4: "best_available"}
_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
               4: "best_available"}
_LIVELINESS = {0: "system_default", 1: "automatic", 3: "manual_by_topic", 4: "unknown",
               5: "best_available"}


def qos_dict(qos) -> dict:
    """One offered QoS profile as rosbag2 (metadata version 9) writes it."""
    return {
        "history": _HISTORY[int(qos.history)], "depth": int(qos.depth),
        "reliability": _RELIABILITY[int(qos.reliability)],
        "durability": _DURABILITY[int(qos.durability)],
        "deadline": dict(_MAX_DURATION), "lifespan": dict(_MAX_DURATION),
        "liveliness": _LIVELINESS[int(qos.liveliness)],
        "liveliness_lease_duration": dict(_MAX_DURATION),
        "avoid_ros_namespace_conventions": False,
    }


def qos_to_yaml(qos) -> str:
    """rosbag2's ``offered_qos_profiles`` string (MCAP channel metadata) of one profile."""
    return yaml.safe_dump([qos_dict(qos)], default_flow_style=False, sort_keys=False)


def prepare_bag_directory(directory: str | os.PathLike, overwrite: bool = False) -> Path:
    """Check (and with ``overwrite`` empty) a bag directory before recording; raise
    ``FileExistsError`` naming what is in the way. Nothing but an earlier recording's files
    (``metadata.yaml``, ``*.mcap``) is ever deleted."""
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise FileExistsError(f"record: {str(d)!r} exists and is not a directory")
    if d.exists():
        if not overwrite:
            raise FileExistsError(f"record: the bag directory {str(d)!r} exists; choose a new "
                                  "one or pass --overwrite")
        others = [p.name for p in d.iterdir()
                  if not (p.is_file() and (p.name == "metadata.yaml" or p.suffix == ".mcap"))]
        if others:
            raise FileExistsError(f"record: {str(d)!r} holds more than a bag ({others[:5]}); "
                                  "not overwriting it")
        for p in d.iterdir():
            p.unlink()
    return d


@dataclass
class TopicSpec:
    """One topic to record: name, message class, subscription QoS."""

    name: str
    msg_type: type
    qos: object
    count: int = 0
    channel_id: int = -1
    first_ns: Optional[int] = None
    last_ns: Optional[int] = None
    extra: dict = field(default_factory=dict)


class McapRecorder:
    """Subscribe (raw) to ``topics`` on ``node`` and write every message to MCAP.

    ``directory`` must not exist (see :func:`prepare_bag_directory`, ``overwrite``); it is
    created, the file is ``<directory>/<basename>_0.mcap`` like rosbag2.
    ``time_offset_ns`` is added to the recorder's clock for the bag's times (module
    docstring). Call :meth:`close` to write the summary, the metadata record and
    ``metadata.yaml``.
    """

    def __init__(self, node, directory: str | os.PathLike, topics: Sequence[tuple],
                 overwrite: bool = False, time_offset_ns: int = 0):
        from mcap.writer import CompressionType, Writer  # noqa: PLC0415

        self.node = node
        self.directory = prepare_bag_directory(directory, overwrite)
        self.time_offset_ns = int(time_offset_ns)
        self.directory.mkdir(parents=True, exist_ok=True)
        base = self.directory.resolve().name or "bag"
        self.path = self.directory / f"{base}_0.mcap"
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="robust_traj_ros mcap recorder")
        self.topics: list[TopicSpec] = []
        self._schemas: dict[str, int] = {}
        self._subs = []
        self._closed = False
        for name, msg_type, qos in topics:
            self.add_topic(name, msg_type, qos)

    def add_topic(self, name: str, msg_type, qos) -> TopicSpec:
        tname = type_name(msg_type)
        if tname not in self._schemas:
            self._schemas[tname] = self._writer.register_schema(
                name=tname, encoding="ros2msg", data=message_definition(msg_type).encode())
        spec = TopicSpec(name, msg_type, qos)
        sub = self.node.create_subscription(
            msg_type, name, lambda data, s=spec: self._on_message(s, data), qos, raw=True)
        spec.name = sub.topic_name                 # resolved: /<namespace>/...
        spec.channel_id = self._writer.register_channel(
            topic=spec.name, message_encoding="cdr", schema_id=self._schemas[tname],
            metadata={"offered_qos_profiles": qos_to_yaml(qos)})
        self.topics.append(spec)
        self._subs.append(sub)
        return spec

    def _on_message(self, spec: TopicSpec, data: bytes) -> None:
        if self._closed:
            return
        now = self.node.get_clock().now().nanoseconds + self.time_offset_ns
        self.write(spec, bytes(data), now)

    def write(self, spec: TopicSpec, data: bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None) -> None:
        """Write one serialized message (CDR bytes) to the topic's channel."""
        self._writer.add_message(channel_id=spec.channel_id, log_time=int(log_time_ns),
                                 data=data, publish_time=int(publish_time_ns
                                                             if publish_time_ns is not None
                                                             else log_time_ns),
                                 sequence=spec.count)
        spec.count += 1
        spec.first_ns = log_time_ns if spec.first_ns is None else min(spec.first_ns, log_time_ns)
        spec.last_ns = log_time_ns if spec.last_ns is None else max(spec.last_ns, log_time_ns)

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics)

    def metadata(self) -> dict:
        firsts = [t.first_ns for t in self.topics if t.first_ns is not None]
        lasts = [t.last_ns for t in self.topics if t.last_ns is not None]
        start = min(firsts) if firsts else 0
        duration = (max(lasts) - start) if lasts else 0
        info = {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": int(duration)},
            "starting_time": {"nanoseconds_since_epoch": int(start)},
            "message_count": int(self.message_count),
            "topics_with_message_count": [
                {"topic_metadata": {
                    "name": t.name, "type": type_name(t.msg_type),
                    "serialization_format": "cdr",
                    "offered_qos_profiles": [qos_dict(t.qos)],
                    "type_description_hash": type_description_hash(t.msg_type)},
                 "message_count": int(t.count)} for t in self.topics],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name,
                       "starting_time": {"nanoseconds_since_epoch": int(start)},
                       "duration": {"nanoseconds": int(duration)},
                       "message_count": int(self.message_count)}],
            "custom_data": {"time_offset_ns": str(self.time_offset_ns)},
            "ros_distro": os.environ.get("ROS_DISTRO", "jazzy"),
        }
        return {"rosbag2_bagfile_information": info}

    def close(self) -> Path:
        """Finish the MCAP file and write ``metadata.yaml``; return the directory."""
        if self._closed:
            return self.directory
        self._closed = True
        for sub in self._subs:
            try:
                self.node.destroy_subscription(sub)
            except Exception:  # noqa: BLE001 - node may already be gone
                pass
        meta = self.metadata()
        text = yaml.safe_dump(meta, default_flow_style=False, sort_keys=False)
        self._writer.add_metadata("rosbag2", {"serialized_metadata": text})
        self._writer.finish()
        self._fh.close()
        # renamed into place: a bag with a metadata.yaml is whole (readers open the bag by it)
        atomic.write_text(self.directory / "metadata.yaml", text)
        return self.directory


def recorded_topics():
    """(topic, message class, QoS) of every topic of the contract (:mod:`.topics`), for
    recording a flight."""
    from diagnostic_msgs.msg import DiagnosticArray  # noqa: PLC0415 (rclpy messages: optional)
    from nav_msgs.msg import Odometry, Path as PathMsg  # noqa: PLC0415
    from rosgraph_msgs.msg import Clock  # noqa: PLC0415
    from sensor_msgs.msg import JointState  # noqa: PLC0415
    from std_msgs.msg import String  # noqa: PLC0415
    from trajectory_msgs.msg import JointTrajectory  # noqa: PLC0415

    from robust_traj_ros.ros import topics  # noqa: PLC0415 (its QoS imports rclpy)

    return [
        (topics.CLOCK_TOPIC, Clock, topics.CLOCK_QOS),
        (topics.REFERENCE_TOPIC, JointTrajectory, topics.REFERENCE_QOS),
        (topics.REFERENCE_PATH_TOPIC, PathMsg, topics.REFERENCE_PATH_QOS),
        (topics.STATE_TOPIC, Odometry, topics.STATE_QOS),   # (the lockstep loop's profile)
        (topics.CONTROLS_TOPIC, JointState, topics.CONTROLS_QOS),
        (topics.CONTROLLER_MODE_TOPIC, String, topics.CONTROLLER_MODE_QOS),
        (topics.ESTIMATE_TOPIC, JointState, topics.ESTIMATE_QOS),
        (topics.DIAGNOSTICS_TOPIC, DiagnosticArray, topics.DIAGNOSTICS_QOS),
    ]


def read_mcap(path: str | os.PathLike) -> dict:
    """Decode every message of an MCAP file (tests, tools): topic -> list of (log_ns, msg).

    Uses ``mcap-ros2-support``'s decoder, i.e. the ``ros2msg`` schemas in the file, not the
    installed Python message classes, so it checks that the file is self-describing.
    """
    from mcap.reader import make_reader  # noqa: PLC0415
    from mcap_ros2.decoder import DecoderFactory  # noqa: PLC0415

    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise FileNotFoundError(f"{path}: no .mcap file")
        path = files[0]
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out
