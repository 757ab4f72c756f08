"""rosbag2 directories with MCAP storage, written the way ``ros2 bag record -s mcap`` writes them.

ROS-free (no rclpy import): :class:`BagWriter` takes serialized CDR bytes and receive stamps, so the
recorder node and the tests share it.

Layout of a bag directory ``<dir>/``::

    metadata.yaml          rosbag2 metadata, version 9 (Jazzy), storage_identifier mcap
    <name>_0.mcap          MCAP, profile ros2, channels cdr, schemas ros2msg

Why not ``rosbags.rosbag2.Writer`` (0.11.9; it does support ``StoragePlugin.MCAP``): it names the
file ``<name>.mcap`` instead of ``<name>_0.mcap``, refuses an existing (even empty) directory, writes
``metadata.yaml`` only at close and keeps completed chunks in a buffered file object, so a
``kill -9`` leaves a directory without metadata and possibly a partial chunk. Here the MCAP part is
the ``mcap`` package's ``Writer`` (chunked, zstd, ~1 MiB chunks, CRCs); the schema text comes from
the installed .msg files (as rosbag2 does it), rosbags' Jazzy typestore being the fallback and the
source of RIHS01 type hashes.

Crash robustness (a ``kill -9`` at any moment):

* the MCAP file is written without a user-space buffer: a completed chunk goes to the kernel in the
  same call that completes it, so every completed chunk survives the process;
* a chunk is completed when it holds ~1 MiB *or* when its oldest message is older than
  ``flush_interval_s`` (default 1 s, checked on every write and on :meth:`BagWriter.tick`), so a
  crash loses at most about one second of data even on slow topics;
* ``metadata.yaml`` exists from the start (zero counts) and is rewritten atomically
  (temporary file + ``os.replace``) whenever a chunk lands on disk, whenever a topic is added and at
  close. Until close it counts only the messages in completed chunks, i.e. exactly the messages
  a reader can get back from a crashed recording's data section.

A crashed bag has no MCAP summary/footer; the ``mcap`` stream reader reads its messages up to the
cut (see :func:`read_mcap_messages_tolerant`); ``mcap recover`` rewrites such a file into a
complete one.
"""
from __future__ import annotations

import io
import os
import re
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import yaml
from mcap.writer import CompressionType, Writer as McapWriter

__all__ = [
    "BagError",
    "BagWriter",
    "DEFAULT_CHUNK_SIZE",
    "MessageDefinitionNotFound",
    "message_definition",
    "read_mcap_messages_tolerant",
    "type_description_hash",
]

DEFAULT_CHUNK_SIZE = 1024 * 1024
ROSBAG2_VERSION = 9          # Jazzy's metadata layout (offered_qos_profiles as a list of maps)
ROS_DISTRO = "jazzy"
METADATA_FILE = "metadata.yaml"
DELIMITER = "=" * 80 + "\n"
_INT64_MAX = 2**63 - 1
_YamlDumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)   # libyaml: ~10x faster

# ROS 2 .msg primitive type names (rosidl); everything else in the type column is a message.
_PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})
_NAME = r"[A-Za-z][A-Za-z0-9_]*"
_TYPE_RE = re.compile(rf"^({_NAME})/(?:({_NAME})/)?({_NAME})$")


class BagError(RuntimeError):
    """A bag cannot be created or written (the text names the directory or topic)."""


class MessageDefinitionNotFound(LookupError):
    """No .msg file and no typestore entry for a message type."""


# --------------------------------------------------------------------------- message definitions

def _split_type(type_name: str) -> tuple[str, str, str]:
    """'pkg/msg/Type' or 'pkg/Type' -> (pkg, 'msg', Type)."""
    match = _TYPE_RE.match(type_name)
    if not match:
        raise ValueError(f"not a ROS message type name: {type_name!r} (expected pkg/msg/Type)")
    pkg, ns, name = match.groups()
    return pkg, ns or "msg", name


def _share_prefixes() -> list[Path]:
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(Path(sys.prefix))   # the PyPI ROS wheels install share/<pkg>/ under the venv
    return prefixes


@lru_cache(maxsize=None)
def _msg_file_text(pkg: str, ns: str, name: str) -> str | None:
    for prefix in _share_prefixes():
        path = prefix / "share" / pkg / ns / f"{name}.msg"
        if path.is_file():
            return path.read_text(encoding="utf-8")
    return None


def _msg_dependencies(text: str, package: str) -> set[str]:
    """Message types used by the fields of one .msg text, as 'pkg/Type'."""
    deps: set[str] = set()
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        if len(parts) < 2:
            continue
        typ = re.sub(r"\[[^\]]*\]$", "", parts[0])      # int32[] / int32[3] / int32[<=3]
        typ = re.sub(r"<=\d+$", "", typ)                # string<=10
        if typ in _PRIMITIVES:
            continue
        if "/" in typ:
            pkg, _ns, name = _split_type(typ)
        else:
            pkg, name = package, typ
        deps.add(f"{pkg}/{name}")
    return deps


def _definition_from_msg_files(type_name: str) -> str | None:
    """rosbag2's LocalMessageDefinitionSource, for .msg: the root text, then every dependency
    (depth-first, each level sorted, each type once) after a delimiter line and 'MSG: pkg/Type'."""
    pkg, ns, name = _split_type(type_name)
    root = _msg_file_text(pkg, ns, name)
    if root is None:
        return None
    seen: set[str] = set()

    def expand(text: str, package: str, depth: int) -> str:
        if depth > 50:
            raise MessageDefinitionNotFound(f"recursion too deep resolving {type_name}")
        out = text
        for dep in sorted(_msg_dependencies(text, package)):
            if dep in seen:
                continue
            seen.add(dep)
            dep_pkg, dep_name = dep.split("/")
            dep_text = _msg_file_text(dep_pkg, "msg", dep_name)
            if dep_text is None:
                raise MessageDefinitionNotFound(
                    f"{type_name}: no .msg file for its dependency {dep}")
            out += "\n" + DELIMITER + f"MSG: {dep}\n" + expand(dep_text, dep_pkg, depth + 1)
        return out

    return expand(root, pkg, 0)


@lru_cache(maxsize=None)
def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def _normalise(type_name: str) -> str:
    pkg, ns, name = _split_type(type_name)
    return f"{pkg}/{ns}/{name}"


@lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` definition of ``pkg/msg/Type``, dependencies included, as rosbag2 stores it
    in an MCAP schema: from the installed .msg files (comments kept), else from rosbags' Jazzy
    typestore. Raises :class:`MessageDefinitionNotFound`."""
    type_name = _normalise(type_name)
    text = _definition_from_msg_files(type_name)
    if text is not None:
        return text
    store = _typestore()
    if type_name in store.fielddefs:
        text, _md5 = store.generate_msgdef(type_name, ros_version=2)
        return text
    raise MessageDefinitionNotFound(
        f"no message definition for {type_name}: no share/*/msg/*.msg under "
        f"{[str(p) for p in _share_prefixes()]} and not in rosbags' ROS2_JAZZY typestore")


@lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """RIHS01 type hash (REP 2011) as rosbag2 writes it in metadata.yaml ('' when unknown)."""
    type_name = _normalise(type_name)
    store = _typestore()
    try:
        if type_name not in store.fielddefs:
            from rosbags.typesys import get_types_from_msg
            store.register(get_types_from_msg(message_definition(type_name), type_name))
        return store.hash_rihs01(type_name)
    except Exception:   # noqa: BLE001 - the hash is informative only; never fail a recording on it
        return ""


# --------------------------------------------------------------------------- MCAP output stream

class _DirectFile:
    """Unbuffered binary output for mcap's Writer: each write() reaches the kernel before it
    returns. mcap's chunked Writer only writes when a chunk is complete (chunk + its message
    indexes), at start and at finish, so this costs a few syscalls per chunk.

    (Passing a raw ``FileIO`` would not do: mcap wraps a ``RawIOBase`` in a ``BufferedWriter``.)"""

    def __init__(self, path: Path):
        self._raw = io.FileIO(path, "xb")
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            written = self._raw.write(view)
            view = view[written:]
        self._pos += total
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._raw.fileno())

    def close(self) -> None:
        self._raw.close()


# --------------------------------------------------------------------------- the writer

@dataclass
class _Topic:
    name: str
    type: str
    schema_id: int
    offered_qos_profiles: list[dict]
    type_hash: str
    channel_id: int | None = None   # registered with the first message (or at close)
    count: int = 0            # messages handed to the MCAP writer
    durable_count: int = 0    # of these, in chunks already on disk


@dataclass
class _Span:
    start: int = _INT64_MAX
    end: int = 0
    count: int = 0

    def add(self, stamp_ns: int) -> None:
        if stamp_ns < self.start:
            self.start = stamp_ns
        if stamp_ns > self.end:
            self.end = stamp_ns
        self.count += 1


@dataclass
class BagSummary:
    path: Path
    mcap_path: Path
    message_count: int
    counts: dict[str, int] = field(default_factory=dict)
    duration_ns: int = 0


def _qos_yaml(profiles: Sequence[Mapping]) -> str:
    """MCAP channel metadata 'offered_qos_profiles' (a YAML string; '[]' when none, since
    rosbag2 decodes it as a sequence and an empty string is not one)."""
    return yaml.safe_dump(list(profiles), sort_keys=False).strip() if profiles else "[]"


class BagWriter:
    """Write one rosbag2 directory with MCAP storage.

    ``topics`` maps topic name -> type name (``sensor_msgs/msg/JointState``); more topics can be
    added later with :meth:`add_topic`. ``directory`` must not exist or be an empty directory.
    ``write(topic, stamp_ns, cdr_bytes)`` stores one message with log time = publish time =
    ``stamp_ns`` (rosbag2 semantics: the receive time). Not thread-safe: call from one thread.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        topics: Mapping[str, str] | None = None,
        *,
        offered_qos_profiles: Mapping[str, Sequence[Mapping]] | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval_s: float | None = 1.0,
        monotonic: Callable[[], float] = time.monotonic,
    ):
        self.path = Path(directory)
        if self.path.exists():
            if not self.path.is_dir():
                raise BagError(f"bag output {self.path} exists and is not a directory")
            if any(self.path.iterdir()):
                raise BagError(
                    f"bag output directory {self.path} exists and is not empty; "
                    "refusing to overwrite it (choose a new output_dir)")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BagError(f"cannot create bag directory {self.path}: {exc}") from exc
        self.mcap_path = self.path / f"{self.path.resolve().name}_0.mcap"
        self.metadata_path = self.path / METADATA_FILE
        self._monotonic = monotonic
        self._flush_interval = flush_interval_s
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._span = _Span()           # all messages written
        self._durable = _Span()        # messages in chunks on disk
        self._chunk_opened_at: float | None = None
        self._closed = False

        compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                        "none": CompressionType.NONE, "": CompressionType.NONE}
        if compression not in compressions:
            raise BagError(f"unknown MCAP chunk compression {compression!r}")
        try:
            self._stream = _DirectFile(self.mcap_path)
        except OSError as exc:
            raise BagError(f"cannot create {self.mcap_path}: {exc}") from exc
        self._mcap = McapWriter(self._stream, chunk_size=chunk_size,
                                compression=compressions[compression])
        try:
            lib = f"lepex_ros bag_recorder; mcap-python {version('mcap')}"
        except PackageNotFoundError:   # pragma: no cover
            lib = "lepex_ros bag_recorder"
        self._mcap.start(profile="ros2", library=lib)
        qos = offered_qos_profiles or {}
        for topic, type_name in (topics or {}).items():
            self._add_topic(topic, type_name, qos.get(topic, ()), None)
        self.write_metadata()

    # ----------------------------------------------------------------- topics

    @property
    def topics(self) -> dict[str, str]:
        return {t.name: t.type for t in self._topics.values()}

    @property
    def counts(self) -> dict[str, int]:
        return {t.name: t.count for t in self._topics.values()}

    @property
    def message_count(self) -> int:
        return self._span.count

    @property
    def closed(self) -> bool:
        return self._closed

    def add_topic(self, topic: str, type_name: str, *,
                  offered_qos_profiles: Sequence[Mapping] = (),
                  type_hash: str | None = None) -> None:
        """Add a topic (a channel; its schema once per type). ``offered_qos_profiles``: the
        publishers' QoS as rosbag2 v9 maps (history, depth, reliability, durability, deadline,
        lifespan, liveliness, liveliness_lease_duration, avoid_ros_namespace_conventions)."""
        self._check_open()
        self._add_topic(topic, type_name, offered_qos_profiles, type_hash)
        self.write_metadata()

    def _add_topic(self, topic, type_name, profiles, type_hash) -> None:
        if topic in self._topics:
            raise BagError(f"topic {topic} is already in bag {self.path}")
        type_name = _normalise(type_name)
        try:
            definition = message_definition(type_name)
        except MessageDefinitionNotFound as exc:
            raise BagError(f"topic {topic}: {exc}") from exc
        type_hash = type_hash or type_description_hash(type_name)
        if type_name not in self._schemas:
            self._schemas[type_name] = self._mcap.register_schema(
                name=type_name, encoding="ros2msg", data=definition.encode())
        profiles = [dict(p) for p in profiles]
        self._topics[topic] = _Topic(topic, type_name, self._schemas[type_name], profiles,
                                     type_hash)

    def _register_channel(self, entry: _Topic) -> None:
        # Done lazily, with the first message, so that the channel's offered_qos_profiles (what
        # rosbag2 reads back from an MCAP file, e.g. for ros2 bag play) can still be filled in
        # when a topic was added before its publishers existed.
        entry.channel_id = self._mcap.register_channel(
            topic=entry.name, message_encoding="cdr", schema_id=entry.schema_id,
            metadata={"offered_qos_profiles": _qos_yaml(entry.offered_qos_profiles),
                      "topic_type_hash": entry.type_hash})

    def set_offered_qos_profiles(self, topic: str, profiles: Sequence[Mapping]) -> None:
        """Update a topic's offered QoS (e.g. once its publishers appear): in metadata.yaml always,
        in the MCAP channel if its first message has not been written yet."""
        self._check_open()
        self._topics[topic].offered_qos_profiles = [dict(p) for p in profiles]
        self.write_metadata()

    # ----------------------------------------------------------------- writing

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Append one serialized (CDR) message received at ``stamp_ns``, stored verbatim.

        Pass the middleware's bytes (a ``raw=True`` subscription). Note that
        ``rclpy.serialization.serialize_message`` under rmw_fastrtps_cpp 8.4.3 returns a buffer
        with a few trailing uninitialised bytes past the CDR end, which rosbags 0.11.9 then
        refuses to decode ("CDR message size mismatch")."""
        if self._closed:
            raise BagError(f"bag {self.path} is closed")
        try:
            entry = self._topics[topic]
        except KeyError:
            raise BagError(f"topic {topic} was not added to bag {self.path}") from None
        stamp_ns = int(stamp_ns)
        if entry.channel_id is None:
            self._register_channel(entry)
        before = self._stream.tell()
        self._mcap.add_message(channel_id=entry.channel_id, log_time=stamp_ns, data=data,
                               publish_time=stamp_ns)
        entry.count += 1
        self._span.add(stamp_ns)
        if self._stream.tell() != before:
            # This message completed a chunk: it and everything before it are on disk.
            self._chunk_landed()
        elif self._chunk_opened_at is None:
            self._chunk_opened_at = self._monotonic()
        else:
            self.tick()

    def tick(self) -> None:
        """Complete the open chunk if it is older than ``flush_interval_s`` (call this at least
        every second or so when messages may stop arriving; :meth:`write` calls it too)."""
        if (self._closed or self._chunk_opened_at is None or self._flush_interval is None
                or self._monotonic() - self._chunk_opened_at < self._flush_interval):
            return
        self.flush()

    def flush(self) -> None:
        """Complete the open chunk now (written to the kernel) and rewrite metadata.yaml."""
        self._check_open()
        if self._span.count != self._durable.count:
            self._mcap.flush()
            self._chunk_landed()

    def _chunk_landed(self) -> None:
        for entry in self._topics.values():
            entry.durable_count = entry.count
        self._durable = _Span(self._span.start, self._span.end, self._span.count)
        self._chunk_opened_at = None
        self.write_metadata()

    # ----------------------------------------------------------------- metadata

    def _metadata(self, final: bool) -> dict:
        span = self._span if final else self._durable
        start = span.start if span.count else 0
        duration = span.end - span.start if span.count else 0
        topics = []
        for entry in self._topics.values():
            topics.append({
                "topic_metadata": {
                    "name": entry.name,
                    "type": entry.type,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": entry.offered_qos_profiles,
                    "type_description_hash": entry.type_hash,
                },
                "message_count": entry.count if final else entry.durable_count,
            })
        return {"rosbag2_bagfile_information": {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": span.count,
            "topics_with_message_count": topics,
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.mcap_path.name],
            "files": [{
                "path": self.mcap_path.name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": span.count,
            }],
            "custom_data": {},
            "ros_distro": ROS_DISTRO,
        }}

    def write_metadata(self, *, final: bool = False) -> None:
        """Atomically (temporary file + os.replace) rewrite metadata.yaml. Until the bag is closed
        it counts only messages already on disk, so it never claims more than a reader finds."""
        text = yaml.dump(self._metadata(final), Dumper=_YamlDumper, sort_keys=False,
                         default_flow_style=False)
        tmp = self.path / f".{METADATA_FILE}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, self.metadata_path)

    # ----------------------------------------------------------------- closing

    def close(self) -> BagSummary:
        """Finish the MCAP file (last chunk, summary, footer) and write the final metadata.yaml.
        Idempotent: later calls only return the summary."""
        if not self._closed:
            self._closed = True
            try:
                for entry in self._topics.values():
                    if entry.channel_id is None:     # no message: still list the channel
                        self._register_channel(entry)
                info = self._metadata(final=True)["rosbag2_bagfile_information"]
                self._mcap.add_metadata("rosbag2", {
                    "serialized_metadata": yaml.safe_dump(info, sort_keys=False),
                    "ROS_DISTRO": ROS_DISTRO,
                })
                self._mcap.finish()
                self._stream.fsync()
            finally:
                self._stream.close()
                self.write_metadata(final=True)
        return BagSummary(self.path, self.mcap_path, self._span.count, self.counts,
                          self._span.end - self._span.start if self._span.count else 0)

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {self.path} is closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- reading back

def read_mcap_messages_tolerant(path: str | os.PathLike) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) for every message in the data section of an MCAP file, also one
    cut short by a crash (no summary/footer, a partial last record): reading stops at the cut."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, skip_magic=False)
        records = reader.records
        while True:
            try:
                record = next(records)
            except (StopIteration, McapError):   # the end, or the cut (EndOfFile)
                return
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message):
                yield channels[record.channel_id], record.log_time, bytes(record.data)
