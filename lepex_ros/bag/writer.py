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

Cost and memory over a long recording (issue 11): :meth:`BagWriter.write` appends the MCAP
message record itself (:class:`_FastMessages`, the bytes mcap 1.6.0's ``add_message`` writes, at
about half its cost), and the chunk indexes the summary needs are kept serialised
(:class:`_PackedChunkIndexes`, ~130 B per chunk instead of ~580 B of Python objects); nothing
else grows with the number of messages.

A crashed bag has no MCAP summary/footer; the ``mcap`` stream reader reads its messages up to the
cut (see :func:`lepex_ros.bag.mcap_scan.read_mcap_messages_tolerant`); ``mcap recover`` (Go CLI), :func:`recover_bag` or
``python -m lepex_ros.bag recover CUT_BAG NEW_BAG`` rewrite such a bag into a complete one
(rosbags' Reader, ``ros2 bag info`` and the seeking mcap reader need the summary/footer).

Write failures (disk full ``ENOSPC``, quota, ``EIO``, a read-only remount: any ``OSError`` while
writing the MCAP file or metadata.yaml):

* at construction: :class:`BagError` naming the path, the errno and its symbol (what was created
  is removed again, so a retry with the same directory is not refused as "not empty");
* later (:meth:`BagWriter.write`, :meth:`~BagWriter.tick`, :meth:`~BagWriter.flush`,
  :meth:`~BagWriter.add_topic`, :meth:`~BagWriter.close`): the writer *fails* once and for all
  (:attr:`BagWriter.error`): the MCAP file is truncated back to the end of the last completed
  chunk (a partly written chunk is dropped whole, which also gives its space back), closed, and
  metadata.yaml is rewritten for what is on disk (best effort: if even that fails the previous
  metadata.yaml stays, which counts fewer messages, never more). ``write``/``tick``/``flush``/
  ``add_topic`` raise :class:`BagWriteError` (errno, path); ``close`` does not raise, it returns a
  :class:`BagSummary` with ``error`` set and the counts of what is on disk. The file is then a cut
  MCAP like a crashed one: every completed chunk is readable up to the cut.
"""
from __future__ import annotations

import errno as errno_mod
import io
import os
import re
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import yaml
from mcap.data_stream import RecordBuilder
from mcap.writer import CompressionType, Writer as McapWriter

from .mcap_scan import McapRecordScan, read_mcap_messages_tolerant, scan_mcap_records  # noqa: F401

__all__ = [
    "BagError",
    "BagSummary",
    "BagWriteError",
    "BagWriter",
    "DEFAULT_CHUNK_SIZE",
    "McapRecordScan",
    "MessageDefinitionNotFound",
    "message_definition",
    "read_mcap_messages_tolerant",
    "recover_bag",
    "scan_mcap_records",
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


def os_error_text(exc: OSError) -> str:
    """``No space left on device (errno 28 ENOSPC)``: the strerror with the errno and its symbol."""
    if exc.errno is None:
        return str(exc)
    return f"{exc.strerror or os.strerror(exc.errno)} (errno {exc.errno} {errno_mod.errorcode.get(exc.errno, '?')})"


class BagWriteError(BagError):
    """Writing a bag failed (disk full, I/O error, ...); the writer has stopped for good.

    ``errno`` (e.g. ``errno.ENOSPC``), ``path`` (the file being written), ``os_error`` (the
    original exception), ``bag`` (the bag directory)."""

    def __init__(self, bag: Path, path: Path, exc: OSError, what: str):
        self.bag, self.path, self.os_error, self.errno = Path(bag), Path(path), exc, exc.errno
        super().__init__(f"{what} {path} failed: {os_error_text(exc)}; bag {bag}: recording stopped, "
                         "the completed chunks stay readable")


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
        self.path = path
        self._raw = io.FileIO(path, "xb")
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            written = self._raw.write(view)
            if written is None:      # pragma: no cover - only non-blocking descriptors do this
                continue
            view = view[written:]
            self._pos += written
        return total

    def truncate(self, pos: int) -> None:
        """Cut the file back to ``pos`` bytes (drop a partly written record)."""
        os.ftruncate(self._raw.fileno(), pos)
        self._pos = pos

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._raw.fileno())

    def close(self) -> None:
        self._raw.close()


# --------------------------------------------------------------------------- the writer

class _PackedChunkIndexes:
    """Stand-in for the list in which mcap's ``Writer`` keeps one ``ChunkIndex`` per chunk for
    the summary it writes at ``finish()``: each index is kept serialised (its MCAP record, ~130 B
    with 6 channels) instead of as Python objects (a dataclass and a dict, ~580 B measured with
    tracemalloc). With a chunk completed every second (the 1 s flush of the loop topics) that
    was the one real growth of the recorder's Python heap, ~35 KiB/min; now ~8 KiB/min.
    ``finish()`` only iterates it and calls ``write(builder)`` on what it yields."""

    __slots__ = ("_data", "_n")

    def __init__(self) -> None:
        self._data = bytearray()
        self._n = 0

    def append(self, index) -> None:
        builder = RecordBuilder()
        index.write(builder)
        self._data += builder.end()
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __iter__(self):
        if self._n:
            yield _RawRecords(bytes(self._data))


class _RawRecords:
    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # opcode, record length, channel, sequence, log time, publish time
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_FAST_PATH_MCAP = ("1.6.0",)                # the mcap versions whose Writer internals it mirrors


class _FastMessages:
    """``Writer.add_message(channel_id, log_time, data, publish_time)`` of mcap 1.6.0's
    chunked writer without its per-message ``Message`` object and eight small writes: the same
    record bytes into the open chunk, the same chunk message index, start/end times and
    statistics (test_bag_recorder.py checks that the file is byte for byte the same). Measured
    here, :meth:`BagWriter.write` with chunk completion (zstd) included: 7-9 us per message
    instead of 14-23 us. :meth:`create` returns None for another mcap version (then
    ``add_message`` is used)."""

    __slots__ = ("_stats", "_chunk", "_chunk_size", "_finalize", "_index_cls")

    @classmethod
    def create(cls, writer: McapWriter) -> "_FastMessages | None":
        try:
            if version("mcap") not in _FAST_PATH_MCAP:
                return None
            return cls(writer)
        except (PackageNotFoundError, AttributeError):
            return None

    def __init__(self, writer: McapWriter):
        from mcap.records import MessageIndex

        self._stats = writer._Writer__statistics
        self._chunk = writer._Writer__chunk_builder
        self._chunk_size = writer._Writer__chunk_size
        self._finalize = writer._Writer__finalize_chunk
        self._index_cls = MessageIndex
        if self._chunk is None or not hasattr(self._chunk.record_writer, "_buffer"):
            raise AttributeError("not a chunked mcap 1.6 writer")

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        stats, chunk = self._stats, self._chunk
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = self._index_cls(channel_id=channel_id, records=[])
        buf = chunk.record_writer._buffer           # replaced by a new one at each chunk end
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, _MESSAGE_FIXED + len(data), channel_id, 0,
                                     log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:
            self._finalize()


def _pack_chunk_indexes(writer: McapWriter) -> None:
    """Swap the writer's chunk index list for :class:`_PackedChunkIndexes` (mcap 1.6.0's private
    ``Writer.__chunk_indices``; a version without it keeps its list)."""
    name = "_Writer__chunk_indices"
    if isinstance(getattr(writer, name, None), list) and not getattr(writer, name):
        setattr(writer, name, _PackedChunkIndexes())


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
    """What a closed bag holds. After a write failure: the messages on disk, and ``error``."""

    path: Path
    mcap_path: Path
    message_count: int
    counts: dict[str, int] = field(default_factory=dict)
    duration_ns: int = 0
    error: str | None = None          # the write failure that stopped the recording, if any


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

    A failed write (``OSError``: disk full, I/O error) stops the writer for good, see the module
    docstring: :attr:`error` is then the :class:`BagWriteError`, the file holds the completed
    chunks, and :meth:`close` returns their counts (``BagSummary.error`` set) without raising.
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
        compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                        "none": CompressionType.NONE, "": CompressionType.NONE}
        if compression not in compressions:
            raise BagError(f"unknown MCAP chunk compression {compression!r}")
        if self.path.exists():
            if not self.path.is_dir():
                raise BagError(f"bag output {self.path} exists and is not a directory")
            if any(self.path.iterdir()):
                raise BagError(
                    f"bag output directory {self.path} exists and is not empty; "
                    "refusing to overwrite it (choose a new output_dir)")
        created_dirs = [p for p in (self.path, *self.path.parents) if not p.exists()]
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BagError(f"cannot create bag directory {self.path}: {os_error_text(exc)}"
                           + (f" at {exc.filename}" if exc.filename and str(exc.filename) != str(self.path)
                              else "")) from exc
        self.mcap_path = self.path / f"{self.path.resolve().name}_0.mcap"
        self.metadata_path = self.path / METADATA_FILE
        self._monotonic = monotonic
        self._flush_interval = flush_interval_s
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._span = _Span()           # all messages written
        self._durable = _Span()        # messages in chunks on disk
        self._durable_pos = 0          # end of the last completed chunk (and its indexes) [bytes]
        self._chunk_opened_at: float | None = None
        self._closed = False
        self._mcap_done = False        # summary and footer written (the file is complete)
        self.error: BagWriteError | None = None

        try:
            try:
                self._stream = _DirectFile(self.mcap_path)
            except OSError as exc:
                raise BagError(f"cannot create {self.mcap_path} in bag directory {self.path}: "
                               f"{os_error_text(exc)}") from exc
            self._mcap = McapWriter(self._stream, chunk_size=chunk_size,
                                    compression=compressions[compression])
            _pack_chunk_indexes(self._mcap)
            self._fast = _FastMessages.create(self._mcap)
            try:
                lib = f"lepex_ros bag_recorder; mcap-python {version('mcap')}"
            except PackageNotFoundError:   # pragma: no cover
                lib = "lepex_ros bag_recorder"
            try:
                self._mcap.start(profile="ros2", library=lib)
                self._durable_pos = self._stream.tell()
                qos = offered_qos_profiles or {}
                for topic, type_name in (topics or {}).items():
                    self._add_topic(topic, type_name, qos.get(topic, ()), None)
                self.write_metadata()
            except OSError as exc:
                raise BagError(f"cannot write to bag directory {self.path} "
                               f"({exc.filename or self.mcap_path}): {os_error_text(exc)}") from exc
        except BaseException:
            self._remove_partial(created_dirs)
            raise

    def _remove_partial(self, created_dirs: list[Path]) -> None:
        """After a failed construction: remove the files made here and the directories created
        (only if empty), so that a retry with the same directory is not refused as not empty."""
        stream = getattr(self, "_stream", None)
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass
            _unlink(self.mcap_path)
        _unlink(self.metadata_path)
        _unlink(self.path / f".{METADATA_FILE}.tmp")
        for d in created_dirs:
            try:
                d.rmdir()
            except OSError:
                break

    # ----------------------------------------------------------------- topics

    @property
    def topics(self) -> dict[str, str]:
        return {t.name: t.type for t in self._topics.values()}

    @property
    def counts(self) -> dict[str, int]:
        """Messages handed to the writer, per topic."""
        return {t.name: t.count for t in self._topics.values()}

    @property
    def durable_counts(self) -> dict[str, int]:
        """Messages in completed chunks (on disk), per topic."""
        return {t.name: t.durable_count for t in self._topics.values()}

    @property
    def message_count(self) -> int:
        return self._span.count

    @property
    def durable_message_count(self) -> int:
        return self._durable.count

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def failed(self) -> bool:
        return self.error is not None

    def add_topic(self, topic: str, type_name: str, *,
                  offered_qos_profiles: Sequence[Mapping] = (),
                  type_hash: str | None = None, definition: str | None = None) -> None:
        """Add a topic (a channel; its schema once per type). ``offered_qos_profiles``: the
        publishers' QoS as rosbag2 v9 maps (history, depth, reliability, durability, deadline,
        lifespan, liveliness, liveliness_lease_duration, avoid_ros_namespace_conventions).
        ``definition``: the schema text (default: :func:`message_definition`)."""
        self._check_open()
        try:
            self._add_topic(topic, type_name, offered_qos_profiles, type_hash, definition)
            self.write_metadata()
        except OSError as exc:
            raise self._fail(exc) from exc

    def _add_topic(self, topic, type_name, profiles, type_hash, definition=None) -> None:
        if topic in self._topics:
            raise BagError(f"topic {topic} is already in bag {self.path}")
        type_name = _normalise(type_name)
        if definition is None:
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
        try:
            self.write_metadata()
        except OSError as exc:
            raise self._fail(exc) from exc

    # ----------------------------------------------------------------- writing

    def write(self, topic: str, stamp_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        """Append one serialized (CDR) message received at ``stamp_ns`` (the MCAP log time), stored
        verbatim; ``publish_time_ns``: when its publisher sent it (the DDS source timestamp, as
        Jazzy's rosbag2 records it; default ``stamp_ns``).

        Pass the middleware's bytes (a ``raw=True`` subscription). Note that
        ``rclpy.serialization.serialize_message`` under rmw_fastrtps_cpp 8.4.3 returns a buffer
        with a few trailing uninitialised bytes past the CDR end, which rosbags 0.11.9 then
        refuses to decode ("CDR message size mismatch").

        Raises :class:`BagWriteError` when the disk write fails (the writer is then failed)."""
        if self._closed:
            self._check_open()
        try:
            entry = self._topics[topic]
        except KeyError:
            raise BagError(f"topic {topic} was not added to bag {self.path}") from None
        stamp_ns = int(stamp_ns)
        sent_ns = stamp_ns if publish_time_ns is None else int(publish_time_ns)
        try:
            if entry.channel_id is None:
                self._register_channel(entry)
            before = self._stream.tell()
            if self._fast is not None:
                self._fast.add(entry.channel_id, stamp_ns, data, sent_ns)
            else:
                self._mcap.add_message(channel_id=entry.channel_id, log_time=stamp_ns, data=data,
                                       publish_time=sent_ns)
            entry.count += 1
            self._span.add(stamp_ns)
            if self._stream.tell() != before:
                # This message completed a chunk: it and everything before it are on disk.
                self._chunk_landed()
            elif self._chunk_opened_at is None:
                self._chunk_opened_at = self._monotonic()
            elif (self._flush_interval is not None
                  and self._monotonic() - self._chunk_opened_at >= self._flush_interval):
                self._complete_chunk()
        except OSError as exc:
            raise self._fail(exc) from exc

    def tick(self) -> None:
        """Complete the open chunk if it is older than ``flush_interval_s`` (call this at least
        every second or so when messages may stop arriving; :meth:`write` checks it too).
        A no-op once closed or failed; raises :class:`BagWriteError` when the write fails."""
        if (self._closed or self._chunk_opened_at is None or self._flush_interval is None
                or self._monotonic() - self._chunk_opened_at < self._flush_interval):
            return
        self.flush()

    def flush(self) -> None:
        """Complete the open chunk now (written to the kernel) and rewrite metadata.yaml."""
        self._check_open()
        try:
            self._complete_chunk()
        except OSError as exc:
            raise self._fail(exc) from exc

    def _complete_chunk(self) -> None:
        if self._span.count != self._durable.count:
            self._mcap.flush()
            self._chunk_landed()

    def _chunk_landed(self) -> None:
        for entry in self._topics.values():
            entry.durable_count = entry.count
        self._durable = _Span(self._span.start, self._span.end, self._span.count)
        self._durable_pos = self._stream.tell()
        self._chunk_opened_at = None
        self.write_metadata()

    # ----------------------------------------------------------------- write failures

    def _fail(self, exc: OSError) -> BagWriteError:
        """Stop for good after a failed write: cut the MCAP file back to its last completed chunk,
        close it, rewrite metadata.yaml for what is on disk (best effort). Returns the error."""
        if self.error is not None:
            return self.error
        path = Path(exc.filename) if getattr(exc, "filename", None) else self.mcap_path
        self.error = BagWriteError(self.path, path, exc, "writing")
        self._closed = True
        if not self._mcap_done:
            try:
                self._stream.truncate(self._durable_pos)     # drop a partly written chunk
            except (OSError, ValueError):
                pass
        try:
            self._stream.close()
        except OSError:
            pass
        try:
            self.write_metadata()            # counts of the completed chunks
        except OSError:
            pass                             # the previous metadata.yaml stays: it counts fewer
        return self.error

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
        it counts only messages already on disk, so it never claims more than a reader finds.
        Raises OSError (its ``filename`` set) when writing fails; the temporary file is removed
        and the previous metadata.yaml stays."""
        text = yaml.dump(self._metadata(final), Dumper=_YamlDumper, sort_keys=False,
                         default_flow_style=False)
        tmp = self.path / f".{METADATA_FILE}.tmp"
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(tmp, self.metadata_path)
        except OSError as exc:
            if not getattr(exc, "filename", None):
                exc.filename = str(tmp)
            _unlink(tmp)
            raise

    # ----------------------------------------------------------------- closing

    def close(self) -> BagSummary:
        """Finish the MCAP file (last chunk, summary, footer) and write the final metadata.yaml.
        Idempotent: later calls only return the summary. Never raises for a failed write: the
        summary then has ``error`` set and counts what is on disk (see the module docstring)."""
        if not self._closed:
            try:
                for entry in self._topics.values():
                    if entry.channel_id is None:     # no message: still list the channel
                        self._register_channel(entry)
                self._complete_chunk()               # the last chunk lands (metadata counts it)
                info = self._metadata(final=True)["rosbag2_bagfile_information"]
                self._mcap.add_metadata("rosbag2", {
                    "serialized_metadata": yaml.safe_dump(info, sort_keys=False),
                    "ROS_DISTRO": ROS_DISTRO,
                })
                self._mcap.finish()
                self._stream.fsync()
                self._mcap_done = True
                self._stream.close()
                self._closed = True
                self.write_metadata(final=True)
            except OSError as exc:
                self._fail(exc)
            finally:
                self._closed = True
                try:
                    self._stream.close()
                except OSError:
                    pass
        return self.summary()

    def summary(self) -> BagSummary:
        """Messages written so far (after a failure: those on disk)."""
        span = self._durable if self.error is not None else self._span
        counts = self.durable_counts if self.error is not None else self.counts
        return BagSummary(self.path, self.mcap_path, span.count, counts,
                          span.end - span.start if span.count else 0,
                          str(self.error) if self.error is not None else None)

    def _check_open(self) -> None:
        if self.error is not None:
            raise self.error
        if self._closed:
            raise BagError(f"bag {self.path} is closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


# --------------------------------------------------------------------------- reading back

def recover_bag(src: str | os.PathLike, dst: str | os.PathLike) -> tuple[BagSummary, list[McapRecordScan]]:
    """Rewrite a cut bag (recorder killed, or stopped by a write failure) as a complete one in the
    new directory ``dst``: every message of the completed chunks, the schemas as recorded, the
    topics, QoS and type hashes of the recorded metadata.yaml (topics without a message too).
    ``src`` is a bag directory or a bare .mcap file. Returns the new bag's summary and, per input
    file, where reading stopped. rosbags' Reader, ``ros2 bag info`` and the seeking mcap reader
    read the result (they need the MCAP summary/footer a cut file lacks)."""
    from mcap.records import Channel, Message, Schema

    src = Path(src)
    meta_topics: dict[str, dict] = {}
    if src.is_dir():
        files: list[Path] = []
        try:
            info = yaml.safe_load((src / METADATA_FILE).read_text(encoding="utf-8"))
            info = info["rosbag2_bagfile_information"]
            files = [src / Path(p).name for p in info.get("relative_file_paths") or []]
            for entry in info.get("topics_with_message_count") or []:
                tm = entry["topic_metadata"]
                meta_topics[tm["name"]] = tm
        except (OSError, KeyError, TypeError, yaml.YAMLError):
            pass
        files = [f for f in files if f.is_file()] or sorted(src.glob("*.mcap"))
    else:
        files = [src]
    if not files:
        raise BagError(f"recover: no MCAP file in {src}")
    scans: list[McapRecordScan] = []
    with BagWriter(dst, flush_interval_s=None) as out:
        for path in files:
            scan = McapRecordScan(path)
            schemas: dict[int, Schema] = {}
            channels: dict[int, str] = {}
            for record in scan_mcap_records(path, scan):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                    if record.topic not in out.topics:
                        schema = schemas.get(record.schema_id)
                        tm = meta_topics.get(record.topic, {})
                        qos = tm.get("offered_qos_profiles")
                        if qos is None:
                            try:
                                qos = yaml.safe_load(record.metadata.get("offered_qos_profiles", "[]")) or []
                            except yaml.YAMLError:
                                qos = []
                        out.add_topic(record.topic, tm.get("type") or schema.name,
                                      offered_qos_profiles=qos,
                                      type_hash=tm.get("type_description_hash")
                                      or record.metadata.get("topic_type_hash") or None,
                                      definition=schema.data.decode() if schema is not None else None)
                elif isinstance(record, Message) and record.channel_id in channels:
                    out.write(channels[record.channel_id], record.log_time, record.data)
            scans.append(scan)
        for name, tm in meta_topics.items():      # listed, but no message survived
            if name not in out.topics:
                out.add_topic(name, tm["type"], offered_qos_profiles=tm.get("offered_qos_profiles") or [],
                              type_hash=tm.get("type_description_hash") or None)
    return out.summary(), scans


def main(argv: list[str] | None = None) -> int:
    """``python -m lepex_ros.bag recover CUT_BAG NEW_BAG``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m lepex_ros.bag",
                                     description="rosbag2/MCAP bag tools of lepex_ros")
    sub = parser.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("recover", help="rewrite a cut bag (crashed or failed recorder) as a complete one")
    rec.add_argument("src", type=Path, help="the cut bag directory (or .mcap file)")
    rec.add_argument("dst", type=Path, help="the new bag directory (must not exist or be empty)")
    args = parser.parse_args(argv)
    try:
        summary, scans = recover_bag(args.src, args.dst)
    except BagError as exc:
        print(f"recover: error: {exc}", file=sys.stderr)
        return 2
    for scan in scans:
        state = "complete" if scan.complete else f"cut: {scan.reason}"
        print(f"{scan.path}: {scan.n_messages} messages in {scan.n_chunks} chunk(s), "
              f"{scan.good_offset} of {scan.size} bytes readable ({state})")
    print(f"{summary.path}: {summary.message_count} messages, complete bag "
          f"({', '.join(f'{t} {n}' for t, n in summary.counts.items())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
