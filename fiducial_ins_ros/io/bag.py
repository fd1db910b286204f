"""rosbag2 (mcap storage) writing and reading with rosbags; messages are rclpy message objects.

Writing: :class:`BagWriter` serialises rclpy messages to CDR (``rclpy.serialization``, C code, no
DDS) and stores them with ``rosbags.rosbag2.Writer`` (storage ``mcap``, rosbag2 metadata version
9 for Jazzy, 8 for Humble), registering each topic with the message definition of the chosen
rosbags typestore. A path ending in ``.mcap`` gives one self-contained mcap file (rosbags writes
a rosbag2 directory; the mcap inside it already holds the rosbag2 metadata record, so the file is
moved out and the directory removed); any other path gives a rosbag2 directory. The writer is
always closed, also when the caller fails half-way (``with`` block): what was written so far is
then a complete, valid bag.

Reading: :class:`BagReader` opens a rosbag2 directory or a single ``.mcap`` with rosbags; the
messages of an indexed ``.mcap`` file with uncompressed chunks (what BagWriter writes) are then
read from a memory map (:class:`_IndexedMcap`: the same messages in the same order, each copied
once instead of four times). A file
whose summary or footer is missing (a recording that was cut off) is read record by record with
the ``mcap`` library's streaming reader instead, up to the first damaged record; the damage is
then raised as :class:`BagError` with the count of messages read, after those messages were
yielded. A file with a summary whose chunks are damaged (fewer messages readable than its index
lists) is a BagError too, after the readable messages. Every failure is a :class:`BagError` with a message for a user, never a bare traceback.
"""
from __future__ import annotations

import importlib
import os
import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

from ..errors import BagError

__all__ = ["BagWriter", "BagReader", "BagMessage", "msgtype_of", "message_class", "TOPIC_TYPES",
           "check_output"]

#: The topics the simulator writes and the estimator reads or writes, with their types.
TOPIC_TYPES = {
    "/imu/data": "sensor_msgs/msg/Imu",
    "/camera/image_raw": "sensor_msgs/msg/Image",
    "/camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/ground_truth/odom": "nav_msgs/msg/Odometry",
    "/fiducial_ins/odom": "nav_msgs/msg/Odometry",
}

_DISTROS = {"jazzy": 9, "humble": 8}


def msgtype_of(msg: Any) -> str:
    """``sensor_msgs/msg/Imu`` for an rclpy ``sensor_msgs.msg.Imu`` instance (or class)."""
    cls = msg if isinstance(msg, type) else type(msg)
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


_CLASSES: dict[str, type] = {}


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Name``; BagError if that package is not installed."""
    cls = _CLASSES.get(msgtype)
    if cls is None:
        try:
            pkg, kind, name = msgtype.split("/")
            cls = getattr(importlib.import_module(f"{pkg}.{kind}"), name)
        except (ValueError, ImportError, AttributeError):
            raise BagError(f"message type {msgtype!r} is not available in this Python "
                           "environment") from None
        _CLASSES[msgtype] = cls
    return cls


def _typestore(distro: str):
    from rosbags.typesys import Stores, get_typestore

    if distro not in _DISTROS:
        raise BagError(f"unknown ROS distro {distro!r} for the bag; use one of {sorted(_DISTROS)}")
    return get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)


def check_output(path: str | Path, force: bool = False, input_path: str | Path | None = None
                 ) -> None:
    """Raise BagError unless a bag can be written at ``path``: its folder exists and is
    writable, and nothing is there (with ``force`` a bag that is there, an ``.mcap`` file or a
    rosbag2 directory, is removed; anything else is left alone and is an error). ``input_path``:
    the bag being read, which is never the output. For a command to check before any work."""
    p = Path(path)
    if input_path is not None and p.resolve() == Path(input_path).resolve():
        raise BagError(f"output bag {p} is the input bag")
    if not p.parent.is_dir():
        raise BagError(f"output folder {p.parent} does not exist")
    if not os.access(p.parent, os.W_OK | os.X_OK):
        raise BagError(f"output folder {p.parent} is not writable")
    if not (p.exists() or p.is_symlink()):
        return
    if not force:
        raise BagError(f"output bag {p} exists already; remove it, choose another name or pass "
                       "--force")
    if p.is_file() and p.suffix == ".mcap":
        p.unlink()
    elif p.is_dir() and not p.is_symlink() and (p / "metadata.yaml").is_file():
        shutil.rmtree(p)
    else:
        raise BagError(f"output {p} exists and is not a bag (an .mcap file or a rosbag2 "
                       "directory); not removing it")


class BagWriter:
    """Write rclpy messages to a rosbag2 mcap. Use as a context manager.

    ``path``: ``NAME.mcap`` (one file) or a directory name (rosbag2 directory); must not exist.
    ``distro``: ``jazzy`` (metadata version 9) or ``humble`` (version 8).
    """

    def __init__(self, path: str | Path, distro: str = "jazzy") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"output bag {self.path} exists already; remove it or choose another name")
        if not self.path.parent.is_dir():
            raise BagError(f"output folder {self.path.parent} does not exist")
        self._typestore = _typestore(distro)
        self._single_file = self.path.suffix == ".mcap"
        if self._single_file:
            self._tmp = Path(tempfile.mkdtemp(prefix=".bag-", dir=self.path.parent))
            self._dir = self._tmp / self.path.stem
        else:
            self._tmp = None
            self._dir = self.path
        self._writer = Writer(self._dir, version=_DISTROS[distro], storage_plugin=StoragePlugin.MCAP)
        self._connections: dict[str, Any] = {}
        self._open = False
        self._append: _McapAppend | None = None
        self.count = 0

    def __enter__(self) -> "BagWriter":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        self._writer.open()
        self._open = True
        self._append = _McapAppend.of(self._writer)

    def _connection(self, topic: str, msgtype: str) -> Any:
        conn = self._connections.get(topic)
        if conn is None:
            try:
                conn = self._writer.add_connection(topic, msgtype, typestore=self._typestore)
            except Exception as e:  # rosbags raises several types for an unknown msgtype
                raise BagError(f"cannot add topic {topic} of type {msgtype}: {e}") from None
            self._connections[topic] = conn
        elif conn.msgtype != msgtype:
            raise BagError(f"topic {topic} was written as {conn.msgtype}, now {msgtype}")
        return conn

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialise ``msg`` (rclpy) and store it at log time ``stamp_ns`` [ns]."""
        from rclpy.serialization import serialize_message

        self.write_raw(topic, msgtype_of(msg), serialize_message(msg), stamp_ns)

    def write_raw(self, topic: str, msgtype: str, data: bytes, stamp_ns: int) -> None:
        """Store already serialised CDR ``data``."""
        conn = self._connections.get(topic)
        if conn is None or conn.msgtype != msgtype:
            conn = self._connection(topic, msgtype)
        if self._append is not None:
            self._append.write(conn.id, int(stamp_ns), data)
        else:
            self._writer.write(conn, int(stamp_ns), data)
        self.count += 1

    def close(self) -> None:
        """Finish the bag (index, summary, metadata). Safe to call twice."""
        if not self._open:
            return
        self._open = False
        self._append = None                     # a late write goes to rosbags, which refuses it
        self._writer.close()
        if self._single_file:
            inner = self._dir / f"{self._dir.name}.mcap"
            inner.replace(self.path)
            shutil.rmtree(self._tmp, ignore_errors=True)


class _McapAppend:
    """What rosbags' ``Writer.write`` and its mcap storage's ``write`` do for one message
    (rosbags 0.11: counts and time ranges kept, the Message record appended to the open chunk,
    the chunk closed past 1 MiB), in one function with one ``struct`` pack: the same bytes in
    the file (test/io/test_bag.py), at 2 us a message instead of 7-10 (the offline run writes
    about 29000 messages for the 60 s default bag: 0.2-0.3 s of its main process). Used only
    when the writer has exactly the parts this relies on (:meth:`of`); otherwise BagWriter
    calls rosbags."""

    _HEAD = struct.Struct("<BQHIQQ")   # opcode, record length, channel, sequence, log, publish
    _CHUNK_LIMIT = 1 << 20             # rosbags closes a chunk past this many bytes

    def __init__(self, writer: Any, storage: Any) -> None:
        self._w = writer
        self._st = storage

    @classmethod
    def of(cls, writer: Any) -> "_McapAppend | None":
        try:
            from importlib.metadata import version
            if not version("rosbags").startswith("0.11."):   # the record layout tested
                return None
            from rosbags.rosbag2.enums import CompressionMode
            from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk
        except ImportError:
            return None
        st = getattr(writer, "storage", None)
        if type(st) is not McapWriter or getattr(writer, "compression_mode", None) \
                is not CompressionMode.NONE or not isinstance(getattr(st, "chunk", None),
                                                             PendingChunk) \
                or st.compression != "" or not all(hasattr(st, a) for a in (
                    "channel_stats", "message_start_time", "message_end_time", "close_chunk")) \
                or not isinstance(getattr(writer, "counts", None), dict) \
                or not all(hasattr(writer, a) for a in ("min_timestamp", "max_timestamp")):
            return None
        return cls(writer, st)

    def write(self, cid: int, t: int, data: bytes | memoryview) -> None:
        st = self._st
        if t < st.message_start_time:
            st.message_start_time = t
        if t > st.message_end_time:
            st.message_end_time = t
        st.channel_stats[cid] += 1
        chunk = st.chunk                        # close_chunk replaces it
        if t < chunk.message_start_time:
            chunk.message_start_time = t
        if t > chunk.message_end_time:
            chunk.message_end_time = t
        bio = chunk.bio
        chunk.msgs[cid].append((t, bio.tell()))
        bio.write(self._HEAD.pack(0x05, 22 + len(data), cid, 0, t, t))
        bio.write(data)
        if bio.tell() > self._CHUNK_LIMIT:
            st.close_chunk()
        w = self._w
        w.counts[cid] += 1
        if t < w.min_timestamp:
            w.min_timestamp = t
        if t > w.max_timestamp:
            w.max_timestamp = t


@dataclass(frozen=True, slots=True)
class BagMessage:
    """One stored message: topic, type (``pkg/msg/Name``), log time [ns], CDR bytes (a
    memoryview of the file with ``BagReader.messages(..., views=True)``)."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes | memoryview

    def decode(self) -> Any:
        """The rclpy message (BagError if the bytes do not decode as its type)."""
        from rclpy.serialization import deserialize_message

        try:
            return deserialize_message(bytes(self.data), message_class(self.msgtype))
        except BagError:
            raise
        except Exception as e:
            raise BagError(f"a {self.msgtype} message on {self.topic} at {self.log_time_ns} ns "
                           f"does not decode: {e}") from None


class BagReader:
    """Read a rosbag2 directory or a single ``.mcap`` file, in log-time order.

    ``topics()`` maps topic -> type; ``messages(topics)`` yields :class:`BagMessage`. Damage is
    raised as BagError after the messages before it were yielded (module docstring).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"bag {self.path} does not exist")
        self._reader = None
        self._fast: _IndexedMcap | None = None
        self._stream_topics: dict[str, str] | None = None
        self.truncated = False
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        from rosbags.rosbag2 import Reader

        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as e:  # ReaderError, FileNotFoundError, YAML errors...
            if self.path.suffix != ".mcap" or not self.path.is_file():
                raise BagError(f"cannot open bag {self.path}: {e}") from None
            self._open_stream(e)
        else:
            self._reader = reader
            self.start_ns, self.end_ns = reader.start_time, reader.end_time
            self._fast = _IndexedMcap.open(self.path) if self.path.is_file() else None

    def _open_stream(self, cause: Exception) -> None:
        """Fall back to reading a file without a usable summary record by record.

        The topics are those declared within the first 1000 messages (writers declare channels
        before a topic's first message); a file whose start does not even parse is a BagError.
        """
        topics: dict[str, str] = {}
        try:
            for k, _ in enumerate(self._stream_messages(None, topics)):
                if k >= 1000:
                    break
        except BagError as e:
            if not topics:
                raise BagError(f"cannot open bag {self.path}: {cause}; reading it record by "
                               f"record failed too: {e}") from None
        self._stream_topics = topics
        self.truncated = True

    def close(self) -> None:
        if self._fast is not None:
            self._fast.close()
            self._fast = None
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def topics(self) -> dict[str, str]:
        """topic -> message type (``pkg/msg/Name``)."""
        if self._reader is not None:
            return {c.topic: c.msgtype for c in self._reader.connections}
        return dict(self._stream_topics or {})

    def messages(self, topics: Iterable[str] | None = None, views: bool = False
                 ) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) in log-time order. ``views``: where the file
        is memory-mapped (:class:`_IndexedMcap`), each message's ``data`` is a read-only
        memoryview of the map instead of a copy (the offline run holds hundreds of images read
        ahead; as copies they cost 300 KB and ~75 page faults each)."""
        wanted = None if topics is None else set(topics)
        if self._reader is not None:
            conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
            if not conns:
                return
            n = 0
            try:
                if self._fast is not None:
                    source = self._fast.messages({c.topic for c in conns}, views)
                else:
                    source = ((c.topic, c.msgtype, int(t), bytes(d))
                              for c, t, d in self._reader.messages(connections=conns))
                for topic, msgtype, t, data in source:
                    n += 1
                    yield BagMessage(topic, msgtype, t, data)
            except BagError:
                raise
            except Exception as e:
                raise BagError(f"bag {self.path} is damaged after {n} messages: {e}") from None
            expected = sum(c.msgcount for c in conns)
            if n < expected:        # a damaged chunk is skipped silently by the reader
                raise BagError(f"bag {self.path} is damaged: its index lists {expected} messages "
                               f"on the topics read, only {n} could be read")
            return
        yield from self._stream_messages(wanted)

    def _stream_messages(self, wanted: set[str] | None,
                         topics_out: dict[str, str] | None = None) -> Iterator[BagMessage]:
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.stream_reader import StreamReader, breakup_chunk

        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        n = 0

        def handle(rec: Any) -> Iterator[BagMessage]:
            nonlocal n
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                if topics_out is not None:
                    topics_out[rec.topic] = channels[rec.id][1]
            elif isinstance(rec, Message) and rec.channel_id in channels:
                topic, msgtype = channels[rec.channel_id]
                if wanted is None or topic in wanted:
                    n += 1
                    yield BagMessage(topic, msgtype, int(rec.log_time), bytes(rec.data))

        try:
            with self.path.open("rb") as f:
                for rec in StreamReader(f, skip_magic=False).records:
                    if isinstance(rec, Chunk):
                        for sub in breakup_chunk(rec, validate_crc=True):
                            yield from handle(sub)
                    else:
                        yield from handle(rec)
        except Exception as e:
            raise BagError(f"bag {self.path} is truncated or damaged after {n} messages "
                           f"({type(e).__name__}: {e})") from None
        raise BagError(f"bag {self.path} has no summary (the recording was cut off); "
                       f"{n} messages were read")


class _IndexedMcap:
    """The messages of one indexed ``.mcap`` file with uncompressed chunks (what BagWriter and
    ``fiducial_ins simulate`` write), read straight from a memory map: each message's bytes are
    copied once. rosbags' reader copies them four times (chunk, chunk stream, record, data),
    which made reading the offline run's 60 s default bag (568 MB) take 0.21 s; this takes
    0.13 s, of which 0.07 s are the parsing and the one copy. Same messages in the same order
    as rosbags: by log time, ties in file order, chunks merged by time when they overlap; a
    chunk's CRC is checked when it has one. Anything else (compressed chunks, no chunk index)
    is left to rosbags: :meth:`open` returns None. A chunk that does not parse is read up to
    the damage; the caller's count against the index then reports it."""

    _REC = struct.Struct("<BQ")             # opcode, record length
    _MSG = struct.Struct("<HIQQ")           # channel id, sequence, log time, publish time
    _CHUNK = struct.Struct("<QQQI")         # start, end, uncompressed size, uncompressed CRC

    def __init__(self, path: Path, f: Any, mm: Any, chunks: list,
                 channels: dict[int, tuple[str, str]]) -> None:
        self.path = path
        self._file, self._mm = f, mm
        self._view = memoryview(mm)
        self._chunks = chunks
        self._channels = channels

    @classmethod
    def open(cls, path: Path) -> "_IndexedMcap | None":
        import mmap

        from mcap.reader import make_reader

        f = path.open("rb")
        try:
            summary = make_reader(f).get_summary()
            chunks = list(summary.chunk_indexes) if summary is not None else []
            if not chunks or any(c.compression for c in chunks):
                f.close()
                return None
            channels = {cid: (ch.topic, summary.schemas[ch.schema_id].name
                              if ch.schema_id in summary.schemas else "")
                        for cid, ch in summary.channels.items()}
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except Exception:                       # rosbags opened it: let rosbags read it
            f.close()
            return None
        chunks.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
        return cls(path, f, mm, chunks, channels)

    def close(self) -> None:
        self._view.release()
        try:
            self._mm.close()
        except BufferError:         # views given out are still referenced: the map closes
            pass                    # when the last of them goes
        self._file.close()

    def messages(self, topics: set[str], views: bool = False
                 ) -> Iterator[tuple[str, str, int, bytes | memoryview]]:
        """(topic, type, log time [ns], CDR bytes) of ``topics``, in log-time order; ``views``:
        memoryviews of the map instead of bytes."""
        wanted = {cid: tc for cid, tc in self._channels.items() if tc[0] in topics}
        chunks = [c for c in self._chunks if any(cid in wanted for cid in c.message_index_offsets)]
        overlap = any(b.message_start_time < a.message_end_time
                      for a, b in zip(chunks, chunks[1:]))
        if not overlap:
            for c in chunks:
                yield from self._chunk(c, wanted, views)
            return
        import heapq

        def keyed(c: Any, rank: int) -> Iterator[tuple[int, int, tuple]]:
            yield c.message_start_time, rank, ()                  # opens the chunk in turn
            for m in self._chunk(c, wanted, views):
                yield m[2], rank, m

        for _, _, m in heapq.merge(*(keyed(c, c.chunk_start_offset) for c in chunks)):
            if m:
                yield m

    def _chunk(self, c: Any, wanted: dict[int, tuple[str, str]], views: bool = False
               ) -> list[tuple]:
        """One chunk's messages of the ``wanted`` channels, by log time (ties in file order)."""
        import zlib

        mm, rec, msg = self._mm, self._REC, self._MSG
        src = self._view if views else mm
        size = len(mm)
        out: list[tuple] = []
        off = c.chunk_start_offset
        if off + 9 + 32 > size or mm[off] != 0x06:
            return out
        _, _, raw_size, crc = self._CHUNK.unpack_from(mm, off + 9)
        # after the header: compression (u32 length + name), records (u64 length + records)
        comp_len = int.from_bytes(mm[off + 37:off + 41], "little")
        start = off + 49 + comp_len
        end = start + raw_size
        if end > size:
            return out
        if crc and zlib.crc32(memoryview(mm)[start:end]) != crc:
            raise BagError(f"bag {self.path} is damaged: its chunk at byte {off} fails its "
                           "checksum")
        pos = start
        last = -1
        ordered = True
        while pos + 9 <= end:
            op, length = rec.unpack_from(mm, pos)
            body = pos + 9
            pos = body + length
            if pos > end:
                break                                             # damaged: stop here
            if op == 0x05 and length >= 22:
                cid, _, t, _ = msg.unpack_from(mm, body)
                tc = wanted.get(cid)
                if tc is not None:
                    if t < last:
                        ordered = False
                    last = t
                    out.append((tc[0], tc[1], t, src[body + 22:pos]))
        if not ordered:
            out.sort(key=lambda m: m[2])                          # stable: ties in file order
        return out
