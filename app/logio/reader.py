"""Reading gvio logs: an MCAP file (ROS 2 profile, CDR) or a ROS 2 bag directory.

``open_log(path, topics, settings)`` validates the file and returns a ``LogReader``; it takes
the topic names (``TopicsConfig``) and its own ``ReaderSettings`` (frame names, the calibration
defaults used where the log is silent), not the whole configuration tree. ``measurements()``
yields ``estimator.types`` measurements in log-time order. Bad messages (undecodable, NaN/inf,
duplicate or backwards stamps, unsupported encodings) are skipped and counted in ``problems``;
each first occurrence is logged with file, topic and message index. A log that cannot be used at
all raises ``LogError`` naming the file and what is wrong.

When a configured topic is absent, the reader looks for the kind by message type (a bag recorded
by someone else: ``/imu/data_raw``, ``/gps/fix``, ``/camera/image_raw/compressed``). With one
candidate it is used (``reader.topics`` holds the names in use, ``topic_notes`` says which were
found so); with several, none is taken and the note names them and the ``--set topics.X=TOPIC``
flag that picks one.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import logging
import math
import re
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap_ros2.decoder import DecoderFactory

from gvio.app.config import FramesConfig, GvioConfig, TopicsConfig
from gvio.app.errors import LogError
from gvio.app.logio import schema as S
from gvio.estimator.config import CalibrationDefaults
from gvio.estimator.types import (
    Calibration,
    CameraFrame,
    CameraIntrinsics,
    GnssFix,
    GroundTruthPose,
    ImuNoise,
    ImuSample,
    Measurement,
    OdometrySample,
)

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
METADATA_NAME = "gvio"

#: kind -> (TopicsConfig field, accepted message types)
KINDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "imu": ("imu", (S.IMU,)),
    "image": ("image_compressed", (S.COMPRESSED_IMAGE,)),
    "image_raw": ("image_raw", (S.IMAGE,)),
    "camera_info": ("camera_info", (S.CAMERA_INFO,)),
    "gnss": ("gnss", (S.NAV_SAT_FIX,)),
    "tf_static": ("tf_static", (S.TF_MESSAGE,)),
    "odom": ("odom", (S.ODOMETRY,)),
    "ground_truth": ("ground_truth", (S.ODOMETRY,)),
}
MEASUREMENT_KINDS = ("imu", "image", "gnss", "odom", "ground_truth")
#: kinds looked up by message type when their configured topic is absent (ground truth is not:
#: another Odometry topic is far more likely the odometry than a truth)
DISCOVERED_KINDS = ("imu", "image", "image_raw", "camera_info", "gnss", "tf_static", "odom")
_ODOM_SEGMENT = re.compile(r"^(.*?)_(\d+)$")
MAX_EXAMPLES = 50


@dataclass
class TopicSummary:
    topic: str
    msgtype: str
    count: int
    first_t_ns: int | None
    last_t_ns: int | None


@dataclass
class LogSummary:
    path: Path
    topics: list[TopicSummary]
    metadata: dict[str, dict[str, str]]
    start_t_ns: int | None
    end_t_ns: int | None
    indexed: bool

    @property
    def duration_s(self) -> float:
        if self.start_t_ns is None or self.end_t_ns is None:
            return 0.0
        return (self.end_t_ns - self.start_t_ns) * 1e-9


@dataclass
class RawMessage:
    """One decoded ROS message with where it came from (for tools such as ``gvio info``)."""

    topic: str
    msgtype: str
    index: int  # index of the message within its topic, from 0
    log_time_ns: int
    msg: Any


def _mcap_files(path: Path) -> list[Path]:
    if path.is_dir():
        meta = path / "metadata.yaml"
        files: list[Path] = []
        if meta.exists():
            try:
                info = yaml.safe_load(meta.read_text()) or {}
                rel = info.get("rosbag2_bagfile_information", {}).get("relative_file_paths", [])
                files = [path / r for r in rel if str(r).endswith(".mcap")]
            except yaml.YAMLError as e:
                raise LogError(f"{meta}: not valid YAML: {e}") from None
        if not files:
            files = sorted(path.glob("*.mcap"))
        if not files:
            hint = ": it is a sqlite3 bag, convert it with `gvio import`" if list(path.glob("*.db3")) else ""
            raise LogError(f"{path}: a directory without .mcap files (expected a ROS 2 bag with MCAP storage){hint}")
        missing = [f for f in files if not f.exists()]
        if missing:
            raise LogError(f"{path}: metadata.yaml lists {missing[0].name}, which does not exist")
        return files
    if not path.exists():
        raise LogError(f"{path}: no such file")
    return [path]


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as e:
        raise LogError(f"{path}: cannot open: {e.strerror}") from None
    if len(head) == 0:
        raise LogError(f"{path}: empty file")
    if head != MCAP_MAGIC:
        hint = " (a ROS 1 bag: convert it with `gvio import`)" if head.startswith(b"#ROSBAG") else ""
        raise LogError(f"{path}: not an MCAP file (bad magic bytes){hint}")


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _vec(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=float)


# ---------------------------------------------------------------------- damage-tolerant MCAP access
# The mcap library stops at the first broken record and, for an unindexed file, sorts all
# messages before yielding any, so a truncated file yields nothing. These two readers keep
# every intact chunk: a damaged chunk (CRC mismatch, undecompressable, bad record) is skipped
# and recorded in ``damage`` with its byte offset; a truncated end is recorded and reading stops.
_HEAD = struct.Struct("<BQ")


def _chunk_records(body: bytes) -> list[Any]:
    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    return breakup_chunk(chunk, validate_crc=True)


def _damage_text(what: Exception) -> str:
    if isinstance(what, CRCValidationError):
        return "CRC mismatch (corrupt data)"
    return f"{type(what).__name__}: {what}" if str(what) else type(what).__name__


def _scan_records(f: Path, stream, damage: dict[tuple[str, int], str]) -> Iterator[Any]:
    """Linear scan: yields Metadata records and ``(schema, channel, message)`` in file order."""
    size = f.stat().st_size
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    stream.seek(len(MCAP_MAGIC))
    pos = len(MCAP_MAGIC)
    while True:
        head = stream.read(_HEAD.size)
        if len(head) < _HEAD.size:
            damage[(str(f), pos)] = f"truncated at byte {pos} of {size} (no footer): the data after it is lost"
            return
        opcode, length = _HEAD.unpack(head)
        if length > size - pos - _HEAD.size:
            damage[(str(f), pos)] = (
                f"truncated: the record at byte {pos} (opcode 0x{opcode:02x}, {length} bytes) "
                f"runs past the end of the file ({size} bytes): it and the rest are lost"
            )
            return
        body = stream.read(length)
        here = pos
        pos += _HEAD.size + length
        try:
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                return
            if opcode == Opcode.CHUNK:
                try:
                    records = _chunk_records(body)
                except Exception as e:  # noqa: BLE001 - skip the damaged chunk, keep the others
                    damage[(str(f), here)] = f"chunk at byte {here}: {_damage_text(e)}: its messages are skipped"
                    continue
            else:
                rs = ReadDataStream(io.BytesIO(body))
                if opcode == Opcode.SCHEMA:
                    records = [Schema.read(rs)]
                elif opcode == Opcode.CHANNEL:
                    records = [Channel.read(rs)]
                elif opcode == Opcode.MESSAGE:
                    records = [Message.read(rs, length)]
                elif opcode == Opcode.METADATA:
                    records = [Metadata.read(rs)]
                else:
                    continue
        except Exception as e:  # noqa: BLE001 - one unreadable record is skipped
            damage[(str(f), here)] = (
                f"record at byte {here} (opcode 0x{opcode:02x}) unreadable ({_damage_text(e)}): skipped"
            )
            continue
        for rec in records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                yield rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    damage[(str(f), here)] = (
                        f"message at byte {here} refers to unknown channel {rec.channel_id}: skipped"
                    )
                    continue
                yield schemas.get(ch.schema_id), ch, rec


def _message_index_count(stream, offset: int) -> int:
    try:
        stream.seek(offset)
        head = stream.read(_HEAD.size)
        opcode, length = _HEAD.unpack(head)
        if opcode != Opcode.MESSAGE_INDEX:
            return 0
        return len(MessageIndex.read(ReadDataStream(io.BytesIO(stream.read(length)))).records)
    except Exception:  # noqa: BLE001 - the count is only for message numbering
        return 0


def _iter_indexed(
    f: Path, stream, summary, wanted: set[str] | None, damage: dict[tuple[str, int], str]
) -> Iterator[tuple[Any, Any, Any, int]]:
    """Messages of an indexed file in log-time order (ties in file order), chunk by chunk."""
    chans = summary.channels
    heap: list[tuple[int, int, int, Any]] = []
    for ci in summary.chunk_indexes:
        ids = list(ci.message_index_offsets)
        if wanted is not None and ids and not any(c in chans and chans[c].topic in wanted for c in ids):
            continue
        heap.append((ci.message_start_time, ci.chunk_start_offset, -1, ci))
    heapq.heapify(heap)
    while heap:
        _t, _off, idx, item = heapq.heappop(heap)
        if idx >= 0:
            ch = chans[item.channel_id]
            yield summary.schemas.get(ch.schema_id), ch, item, 0
            continue
        ci = item
        try:
            stream.seek(ci.chunk_start_offset)
            head = stream.read(_HEAD.size)
            opcode, length = _HEAD.unpack(head)
            if opcode != Opcode.CHUNK or length != ci.chunk_length - _HEAD.size:
                raise ValueError(f"no chunk record where the index points (opcode 0x{opcode:02x})")
            records = _chunk_records(stream.read(length))
        except Exception as e:  # noqa: BLE001 - skip the damaged chunk, keep the others
            damage[(str(f), ci.chunk_start_offset)] = (
                f"chunk at byte {ci.chunk_start_offset} (log time {ci.message_start_time * 1e-9:.3f}-"
                f"{ci.message_end_time * 1e-9:.3f} s): {_damage_text(e)}: its messages are skipped"
            )
            for cid, moff in ci.message_index_offsets.items():
                if cid in chans and (wanted is None or chans[cid].topic in wanted):
                    n = _message_index_count(stream, moff)
                    if n:
                        yield None, chans[cid], None, n
            continue
        for i, rec in enumerate(records):
            if isinstance(rec, Message) and rec.channel_id in chans:
                if wanted is not None and chans[rec.channel_id].topic not in wanted:
                    continue
                heapq.heappush(heap, (rec.log_time, ci.chunk_start_offset, i, rec))


@dataclass(frozen=True)
class ReaderSettings:
    """What the reader needs besides the topic names: the frame names of the static transforms,
    the calibration defaults used where the log is silent, and whether absent topics are looked
    up by message type."""

    frames: FramesConfig = field(default_factory=FramesConfig)
    calibration_defaults: CalibrationDefaults = field(default_factory=CalibrationDefaults)
    find_topics_by_type: bool = True

    @classmethod
    def from_config(cls, config: GvioConfig) -> ReaderSettings:
        return cls(frames=config.frames, calibration_defaults=config.calibration)


class _Skip(Exception):
    """A message that is skipped; the text is the counted reason."""


class LogReader:
    """A validated log. Construct with ``open_log``."""

    def __init__(
        self, path: str | Path, topics: TopicsConfig | None = None, settings: ReaderSettings | None = None
    ) -> None:
        self.path = Path(path)
        self.settings = settings or ReaderSettings()
        self.configured_topics = topics or TopicsConfig()
        self.topics = self.configured_topics  # the names in use (found by type where absent)
        self.topic_notes: list[str] = []  # one line per kind found by type or left ambiguous
        self.files = _mcap_files(self.path)
        for f in self.files:
            _check_magic(f)
        self.problems: Counter[tuple[str, str]] = Counter()
        self.problem_examples: list[str] = []
        self._channels: dict[str, str] = {}  # topic -> message type
        self.metadata_records: dict[str, dict[str, str]] = {}
        self.indexed = True
        self._topic_counts: dict[str, int] = {}
        self._topic_span: dict[str, tuple[int, int]] = {}
        self._summaries: dict[Path, Any] = {}
        self._damage: dict[tuple[str, int], str] = {}  # (file, byte offset) -> what is wrong there
        self._damage_reported: set[tuple[str, int]] = set()
        for f in self.files:
            self._read_summary(f)
        self._report_damage()
        if not self._channels:
            if self._damage:
                first = next(iter(self._damage.values()))
                raise LogError(f"{self.path}: no readable message: {first}")
            raise LogError(f"{self.path}: contains no channels (no messages)")
        self._check_topics()
        self.calibration_problems: list[str] = []
        self._calibration: Calibration | None = None

    # ------------------------------------------------------------------ opening
    def _read_summary(self, f: Path) -> None:
        with open(f, "rb") as stream:
            summary = None
            try:
                summary = SeekingReader(stream).get_summary()
            except Exception as e:  # noqa: BLE001 - truncated or corrupt footer/summary: read sequentially
                log.debug("%s: no usable summary: %s", f, e)
            if summary is not None and summary.chunk_indexes:
                self._summaries[f] = summary
                for ch in summary.channels.values():
                    sch = summary.schemas.get(ch.schema_id)
                    self._channels[ch.topic] = sch.name if sch else ""
                if summary.statistics is not None:
                    for cid, n in summary.statistics.channel_message_counts.items():
                        if cid in summary.channels:
                            topic = summary.channels[cid].topic
                            self._topic_counts[topic] = self._topic_counts.get(topic, 0) + n
                try:
                    stream.seek(0)
                    for md in SeekingReader(stream).iter_metadata():
                        self.metadata_records[md.name] = dict(md.metadata)
                except Exception as e:  # noqa: BLE001 - a damaged metadata record is a counted problem
                    self._problem(str(f), "", f"metadata record unreadable ({type(e).__name__}: {e})")
                return
            # No summary (or no chunk index): scan the file once to learn channels and metadata.
            self.indexed = False
            if summary is None:
                self._problem(str(f), "", "no summary section (truncated or not finalised): reading sequentially")
            for rec in _scan_records(f, stream, self._damage):
                if isinstance(rec, Metadata):
                    self.metadata_records[rec.name] = dict(rec.metadata)
                elif isinstance(rec, tuple):
                    schema, channel, _msg = rec
                    if channel.topic not in self._channels:
                        self._channels[channel.topic] = schema.name if schema else ""
                    self._topic_counts[channel.topic] = self._topic_counts.get(channel.topic, 0) + 1

    def _report_damage(self) -> None:
        for key, text in self._damage.items():
            if key not in self._damage_reported:
                self._damage_reported.add(key)
                self._problem(key[0], "", text)

    def _check_topics(self) -> None:
        expected = {
            getattr(self.configured_topics, field_name): (kind, types) for kind, (field_name, types) in KINDS.items()
        }
        self._usable: dict[str, str] = {}  # kind -> topic
        for topic, (kind, types) in expected.items():
            if topic not in self._channels:
                continue
            got = self._channels[topic]
            if got not in types:
                self._problem(topic, "", f"has type {got!r}, expected {' or '.join(types)}: topic ignored")
                continue
            self._usable[kind] = topic
        if self.settings.find_topics_by_type:
            self._find_topics_by_type()
        if not any(k in self._usable for k in MEASUREMENT_KINDS + ("image_raw",)):
            have = ", ".join(f"{t} ({ty})" for t, ty in sorted(self._channels.items()))
            want = ", ".join(f"{getattr(self.configured_topics, KINDS[k][0])}" for k in MEASUREMENT_KINDS)
            notes = "".join(f"; {n}" for n in self.topic_notes)
            raise LogError(
                f"{self.path}: none of the expected topics ({want}) with the expected types; the log has: {have}{notes}"
            )

    def _find_topics_by_type(self) -> None:
        """Kinds whose configured topic is absent: the one topic of their type, if there is one."""
        claimed = set(self._usable.values()) | {
            getattr(self.configured_topics, KINDS[k][0]) for k in KINDS
        }  # configured names stay theirs even when absent or of another type
        found: dict[str, str] = {}
        for kind in DISCOVERED_KINDS:
            field_name, types = KINDS[kind]
            if kind in self._usable or getattr(self.configured_topics, field_name) in self._channels:
                continue
            cands = sorted(t for t, ty in self._channels.items() if ty in types and t not in claimed)
            if kind == "tf_static":  # /tf carries moving frames; only a latched static topic will do
                cands = [t for t in cands if t.rstrip("/").endswith("tf_static")]
            if not cands:
                continue
            want = getattr(self.configured_topics, field_name)
            if len(cands) == 1:
                self._usable[kind] = found[field_name] = cands[0]
                claimed.add(cands[0])
                self.topic_notes.append(
                    f"{kind}: {cands[0]} ({types[0]}) used for the absent {want} "
                    f"(--set topics.{field_name}=TOPIC picks another)"
                )
            else:
                self.topic_notes.append(
                    f"{kind}: no {want}, and {len(cands)} topics of type {types[0]} ({', '.join(cands)}): "
                    f"none used; pick one with --set topics.{field_name}=TOPIC"
                )
        if found:
            self.topics = self.configured_topics.model_copy(update=found)
        for n in self.topic_notes:
            log.warning("%s: %s", self.path, n)

    @property
    def usable_topics(self) -> dict[str, str]:
        """kind -> topic for every kind the reader reads (configured, or found by type)."""
        return dict(self._usable)

    def topic(self, kind: str) -> str | None:
        """The topic read for a kind (``imu``, ``image``, ``gnss``, ...), or None when there is none."""
        if kind == "image" and "image" not in self._usable:
            return self._usable.get("image_raw")
        return self._usable.get(kind)

    def missing_for_vio(self) -> list[str]:
        """What our VIO needs and this log lacks, each with the flag or topic that supplies it."""
        fr = self.settings.frames
        out = []
        if not self.has("image"):
            out.append(
                f"camera images (no {self.topics.image_compressed} or {self.topics.image_raw}: "
                f"--set topics.image_compressed=TOPIC)"
            )
        if not self.has("imu"):
            out.append(f"IMU (no {self.topics.imu} of type {S.IMU}: --set topics.imu=TOPIC)")
        if self.has("image"):
            cal = self.calibration
            if cal.camera is None:
                out.append(
                    f"camera intrinsics (no usable {self.topics.camera_info} of type {S.CAMERA_INFO}: "
                    f"record it, or --set topics.camera_info=TOPIC)"
                )
            if not self._have_camera_tf:
                out.append(
                    f"camera extrinsics (no {fr.body}->{fr.camera} in {self.topics.tf_static}: "
                    f"--set topics.tf_static=TOPIC, --set frames.body=FRAME / frames.camera=FRAME)"
                )
        return out

    def _problem(self, topic: str, index: int | str, reason: str, warn: bool = True) -> None:
        """Counts a problem; the first of its kind is kept as an example and (``warn``) logged."""
        key = (topic, reason)
        first = key not in self.problems
        self.problems[key] += 1
        if first:
            where = str(self.path) if topic in ("", str(self.path)) else f"{self.path}: {topic}"
            where += f" message {index}" if index != "" else ""
            text = f"{where}: {reason}"
            if len(self.problem_examples) < MAX_EXAMPLES:
                self.problem_examples.append(text)
            if warn:
                log.warning("%s (further ones counted)", text)
            else:
                log.info("%s", text)

    # ------------------------------------------------------------------ metadata
    @property
    def metadata(self) -> dict[str, str]:
        """The ``gvio`` metadata record (empty when the log has none)."""
        return self.metadata_records.get(METADATA_NAME, {})

    def metadata_float(self, key: str) -> float | None:
        v = self.metadata.get(key)
        if v is None:
            return None
        try:
            x = float(v)
        except ValueError:
            self._problem("metadata", "", f"key {key!r} is not a number: {v!r}")
            return None
        return x if math.isfinite(x) else None

    @property
    def enu_origin(self) -> tuple[float, float, float] | None:
        vals = [self.metadata_float(k) for k in ("enu_origin_lat_deg", "enu_origin_lon_deg", "enu_origin_alt_m")]
        if any(v is None for v in vals):
            return None
        return (vals[0], vals[1], vals[2])  # type: ignore[return-value]

    def has(self, kind: str) -> bool:
        """Whether the log has a usable topic of this kind (imu, image, gnss, odom, ...)."""
        if kind == "image":
            return "image" in self._usable or "image_raw" in self._usable
        return kind in self._usable

    def summary(self) -> LogSummary:
        topics = []
        for topic, ty in sorted(self._channels.items()):
            topics.append(TopicSummary(topic, ty, self._topic_counts.get(topic, 0), None, None))
        return LogSummary(self.path, topics, dict(self.metadata_records), None, None, self.indexed)

    # ------------------------------------------------------------------ raw iteration
    def iter_raw_undecoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, int, bytes]]:
        """``(topic, msgtype, index, log_time_ns, cdr_bytes)`` without decoding, in log-time order.

        Cheap: for counting, rates and gaps on image topics. Damaged chunks are skipped and counted.
        """
        wanted = set(topics) if topics is not None else None
        index: Counter[str] = Counter()
        for f in self.files:
            for schema, channel, message, lost in self._iter_file(f, wanted):
                if message is None:  # messages lost in a damaged chunk keep their index numbers
                    index[channel.topic] += lost
                    continue
                i = index[channel.topic]
                index[channel.topic] += 1
                yield channel.topic, (schema.name if schema else ""), i, int(message.log_time), message.data
        self._report_damage()

    def iter_raw(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Decoded ROS messages in log-time order (file order when the log has no index).

        Messages that cannot be decoded are skipped and counted; so are damaged chunks (CRC
        mismatch, undecompressable) and a truncated end of file.
        """
        wanted = set(topics) if topics is not None else None
        index: Counter[str] = Counter()
        factory = DecoderFactory()
        decoders: dict[tuple[int, int], Any] = {}
        bad_channels: dict[tuple[int, int], str] = {}
        for fi, f in enumerate(self.files):
            for schema, channel, message, lost in self._iter_file(f, wanted):
                topic = channel.topic
                if message is None:
                    index[topic] += lost
                    continue
                i = index[topic]
                index[topic] += 1
                key = (fi, channel.id)
                if key in bad_channels:
                    self._problem(topic, i, bad_channels[key])
                    continue
                dec = decoders.get(key)
                if dec is None:
                    reason = None
                    if schema is None or channel.message_encoding != "cdr":
                        reason = f"message encoding {channel.message_encoding!r} is not cdr: skipped"
                    else:
                        try:
                            dec = _fast_decoder(schema)
                            if dec is None:
                                with contextlib.redirect_stderr(io.StringIO()):  # mcap_ros2 prints parse errors
                                    dec = factory.decoder_for(channel.message_encoding, schema)
                        except Exception as e:  # noqa: BLE001 - a broken schema is a counted skip
                            reason = (
                                f"schema {schema.name!r} cannot be parsed ({type(e).__name__}: {str(e)[:120]}): skipped"
                            )
                        if dec is None and reason is None:
                            reason = f"no decoder for schema {schema.name!r}: skipped"
                    if reason is not None:
                        bad_channels[key] = reason
                        self._problem(topic, i, reason)
                        continue
                    decoders[key] = dec
                try:
                    msg = dec(message.data)
                except Exception as e:  # noqa: BLE001 - corrupt payload is a counted skip
                    self._problem(topic, i, f"cannot be decoded as {schema.name} ({type(e).__name__}): skipped")
                    continue
                yield RawMessage(topic, schema.name, i, int(message.log_time), msg)
            self._report_damage()

    def _iter_file(self, f: Path, wanted: set[str] | None) -> Iterator[tuple[Any, Any, Any, int]]:
        """``(schema, channel, message, 0)`` per message; ``(None, channel, None, n)`` for n lost ones."""
        try:
            stream = open(f, "rb")
        except OSError as e:
            self._damage[(str(f), -1)] = f"cannot open: {e.strerror}"
            return
        with stream:
            summary = self._summaries.get(f)
            if summary is None:
                for rec in _scan_records(f, stream, self._damage):
                    if isinstance(rec, tuple) and (wanted is None or rec[1].topic in wanted):
                        yield rec[0], rec[1], rec[2], 0
                return
            yield from _iter_indexed(f, stream, summary, wanted, self._damage)

    # ------------------------------------------------------------------ calibration
    @property
    def calibration(self) -> Calibration:
        """Calibration from /tf_static, camera info, the Imu covariances, metadata and config defaults."""
        if self._calibration is None:
            self._calibration = self._read_calibration()
        return self._calibration

    def _read_calibration(self) -> Calibration:
        cfg = self.settings.calibration_defaults
        fr = self.settings.frames
        T_body_camera: np.ndarray | None = None
        p_body_gnss = np.array(cfg.p_body_gnss_m, dtype=float)
        have_gnss_tf = False
        camera: CameraIntrinsics | None = None
        imu_msgs: list[Any] = []
        imu_t: list[int] = []
        topics = [self._usable[k] for k in ("tf_static", "camera_info", "imu") if k in self._usable]
        for raw in self.iter_raw(topics):
            try:
                if raw.topic == self._usable.get("tf_static"):
                    for tr in raw.msg.transforms:
                        if tr.header.frame_id != fr.body:
                            continue
                        try:
                            T = S.T_from_transform(tr.transform)
                        except ValueError as e:
                            self._problem(raw.topic, raw.index, f"transform {fr.body}->{tr.child_frame_id}: {e}")
                            continue
                        if not np.all(np.isfinite(T)):
                            self._problem(raw.topic, raw.index, f"transform {fr.body}->{tr.child_frame_id} has NaN/inf")
                            continue
                        if tr.child_frame_id == fr.camera:
                            T_body_camera = T
                        elif tr.child_frame_id == fr.gnss:
                            p_body_gnss = T[:3, 3].copy()
                            have_gnss_tf = True
                elif raw.topic == self._usable.get("camera_info") and camera is None:
                    camera = self._camera_info(raw)
                elif raw.topic == self._usable.get("imu") and len(imu_msgs) < 200:
                    imu_msgs.append(raw.msg)
                    imu_t.append(S.stamp_ns(raw.msg.header.stamp))
            except (AttributeError, TypeError, ValueError, IndexError) as e:  # a schema without the expected fields
                self._problem(raw.topic, raw.index, f"malformed {raw.msgtype} ({type(e).__name__}: {e}): ignored")
                continue
            if camera is not None and len(imu_msgs) >= 200 and T_body_camera is not None and have_gnss_tf:
                break
        if "tf_static" not in self._usable:
            self.calibration_problems.append(
                f"{self.path}: no {self.topics.tf_static}: lever arm from the config "
                f"calibration.p_body_gnss_m = ({', '.join(f'{v:g}' for v in p_body_gnss)}) m"
                + (", camera extrinsics unknown" if self.has("image") else "")
            )
        elif not have_gnss_tf:
            self.calibration_problems.append(
                f"{self.path}: {self.topics.tf_static} lacks {fr.body}->{fr.gnss}: lever arm from the config"
            )
        if self.has("image") and T_body_camera is None:
            self.calibration_problems.append(
                f"{self.path}: images but no {fr.body}->{fr.camera} transform in {self.topics.tf_static}"
            )
        if self.has("image") and camera is None:
            self.calibration_problems.append(f"{self.path}: images but no usable {self.topics.camera_info}")
        for p in self.calibration_problems:  # the camera's are said in one line by ``missing_for_vio``'s caller
            self._problem("calibration", "", p.split(": ", 1)[-1], warn=": images but " not in p)
        self._have_camera_tf = T_body_camera is not None
        rate = None
        if len(imu_t) >= 3:
            dt = np.diff(np.asarray(imu_t, dtype=np.int64))
            dt = dt[dt > 0]
            if dt.size:
                rate = 1e9 / float(np.median(dt))
        noise = self._imu_noise(imu_msgs, rate)
        g = self.metadata_float("gravity_mps2") or cfg.gravity_mps2
        return Calibration(
            T_body_camera=T_body_camera if T_body_camera is not None else np.eye(4),
            p_body_gnss_m=p_body_gnss,
            camera=camera,
            imu_noise=noise,
            imu_rate_hz=rate,
            gravity_mps2=g,
        )

    def _camera_info(self, raw: RawMessage) -> CameraIntrinsics | None:
        m = raw.msg
        k = list(m.k)
        if len(k) != 9 or not _finite(*k) or k[0] <= 0 or k[4] <= 0 or m.width <= 0 or m.height <= 0:
            self._problem(raw.topic, raw.index, "camera info with invalid K or size: ignored")
            return None
        d = tuple(float(x) for x in m.d)
        model = m.distortion_model or "plumb_bob"
        if model not in ("plumb_bob", "rational_polynomial") and any(d):
            self._problem(raw.topic, raw.index, f"distortion model {model!r} not supported: treated as undistorted")
            d = ()
        d = (d + (0.0,) * 5)[: max(5, len(d))]
        return CameraIntrinsics(int(m.width), int(m.height), k[0], k[4], k[2], k[5], "plumb_bob", d)

    def _imu_meta(self, name: str) -> float | None:
        """An IMU noise figure from the metadata, under ``imu_<name>`` or ``<name>``."""
        v = self.metadata_float("imu_" + name)
        return v if v is not None else self.metadata_float(name)

    def _imu_noise(self, msgs: list[Any], rate_hz: float | None) -> ImuNoise:
        cfg = self.settings.calibration_defaults
        gyro_nd = self._imu_meta("gyro_noise_density_radps_rthz")
        accel_nd = self._imu_meta("accel_noise_density_mps2_rthz")
        if (gyro_nd is None or accel_nd is None) and msgs and rate_hz:
            try:
                g_var = float(msgs[0].angular_velocity_covariance[0])
                a_var = float(msgs[0].linear_acceleration_covariance[0])
            except (AttributeError, TypeError, ValueError, IndexError):
                g_var = a_var = float("nan")
            if gyro_nd is None and math.isfinite(g_var) and g_var > 0:
                gyro_nd = math.sqrt(g_var / rate_hz)
            if accel_nd is None and math.isfinite(a_var) and a_var > 0:
                accel_nd = math.sqrt(a_var / rate_hz)
        return ImuNoise(
            gyro_noise_density_radps_rthz=gyro_nd or cfg.gyro_noise_density_radps_rthz,
            accel_noise_density_mps2_rthz=accel_nd or cfg.accel_noise_density_mps2_rthz,
            gyro_random_walk_radps2_rthz=self._imu_meta("gyro_random_walk_radps2_rthz")
            or cfg.gyro_random_walk_radps2_rthz,
            accel_random_walk_mps3_rthz=self._imu_meta("accel_random_walk_mps3_rthz")
            or cfg.accel_random_walk_mps3_rthz,
        )

    # ------------------------------------------------------------------ measurements
    def measurements(self, kinds: Iterable[str] = MEASUREMENT_KINDS) -> Iterator[Measurement]:
        """Typed measurements of the given kinds, in log-time order.

        ``image`` covers both the compressed and the raw image topic. Invalid messages are
        skipped and counted in ``problems``.
        """
        kinds = set(kinds)
        if "image" in kinds:
            kinds.add("image_raw")
        topic_kind = {self._usable[k]: k for k in kinds if k in self._usable}
        last_t: dict[str, int] = {}
        odom_frames: dict[str, int] = {}
        for raw in self.iter_raw(topic_kind):
            kind = topic_kind[raw.topic]
            try:
                m = self._convert(kind, raw, odom_frames)
            except _Skip as e:
                self._problem(raw.topic, raw.index, f"{e}: skipped")
                continue
            except (AttributeError, TypeError, ValueError, IndexError) as e:
                self._problem(
                    raw.topic, raw.index, f"malformed {raw.msgtype} ({type(e).__name__}: {_short(e)}): skipped"
                )
                continue
            prev = last_t.get(raw.topic)
            if prev is not None and m.t_ns <= prev:
                what = "duplicate" if m.t_ns == prev else "backwards"
                self._problem(raw.topic, raw.index, f"{what} header stamp: skipped")
                continue
            last_t[raw.topic] = m.t_ns
            yield m

    def _convert(self, kind: str, raw: RawMessage, odom_frames: dict[str, int]) -> Measurement:
        m = raw.msg
        t_ns = S.stamp_ns(m.header.stamp)
        if kind == "imu":
            w = _vec(m.angular_velocity)
            a = _vec(m.linear_acceleration)
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(a))):
                raise _Skip("NaN or infinite angular_velocity/linear_acceleration")
            return ImuSample(t_ns, w, a)
        if kind == "gnss":
            cov = np.asarray(m.position_covariance, dtype=float).reshape(3, 3)
            # Status and covariance validity are judged by the estimator's gating (counted there);
            # here only values that no consumer could use are dropped.
            if not _finite(m.latitude, m.longitude, m.altitude):
                if int(m.status.status) < 0:  # what NMEA drivers publish in an outage
                    raise _Skip(f"no fix (status {int(m.status.status)}) with a NaN position")
                raise _Skip("NaN or infinite latitude/longitude/altitude")
            if not (-90.0 <= m.latitude <= 90.0 and -180.0 <= m.longitude <= 360.0):
                raise _Skip(f"latitude/longitude out of range ({m.latitude}, {m.longitude})")
            return GnssFix(
                t_ns,
                float(m.latitude),
                float(m.longitude),
                float(m.altitude),
                cov,
                int(m.status.status),
                int(m.position_covariance_type),
            )
        if kind in ("odom", "ground_truth"):
            T = S.T_from_pose(m.pose.pose)
            if not np.all(np.isfinite(T)):
                raise _Skip("NaN or infinite pose")
            v_child = _vec(m.twist.twist.linear)
            w_child = _vec(m.twist.twist.angular)
            v_parent = T[:3, :3] @ v_child if np.all(np.isfinite(v_child)) else None
            if kind == "ground_truth":
                return GroundTruthPose(t_ns, T, v_parent, w_child if np.all(np.isfinite(w_child)) else None)
            cov = np.asarray(m.pose.covariance, dtype=float).reshape(6, 6)
            if not np.all(np.isfinite(cov)):
                self._problem(raw.topic, raw.index, "NaN or infinite pose covariance: pose kept without covariance")
                cov = None
            elif not np.any(cov):
                cov = None
            elif np.linalg.eigvalsh(0.5 * (cov + cov.T))[0] < -1e-9 * max(1.0, float(np.abs(cov).max())):
                what = "negative variance" if np.any(np.diag(cov) < 0) else "not positive semi-definite"
                self._problem(raw.topic, raw.index, f"pose covariance {what}: passed on as it is")
            frame = m.header.frame_id
            mt = _ODOM_SEGMENT.match(frame)
            if mt:
                seg = int(mt.group(2))
            else:
                seg = odom_frames.setdefault(frame, len(odom_frames))
            failed = m.child_frame_id.endswith("_failed")
            return OdometrySample(t_ns, T, seg, cov, v_parent, failed)
        if kind == "image":
            if (
                m.format
                and "jpeg" not in m.format.lower()
                and "jpg" not in m.format.lower()
                and "png" not in m.format.lower()
            ):
                raise _Skip(f"compressed format {m.format!r} not supported (jpeg, png)")
            buf = np.frombuffer(bytes(m.data) if not isinstance(m.data, np.ndarray) else m.data, dtype=np.uint8)
            img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
            if img is None:
                raise _Skip("image data cannot be decoded")
            return CameraFrame(t_ns, img)
        if kind == "image_raw":
            return CameraFrame(t_ns, _raw_image_gray(m))
        raise _Skip(f"unhandled kind {kind}")


#: High-rate types decoded with rosbags' generated CDR deserialisers when the log's schema is
#: the standard definition: 2.8x / 2.9x faster than mcap_ros2's generic decoder for Imu and
#: Odometry (41 / 92 us against 117 / 263 us a message on the sample), which at 100 Hz IMU and
#: ground truth is ~7 % of a whole ``gvio run``. Any other schema text (a vendor's own Imu, say)
#: goes to mcap_ros2, which parses the text the log carries. (NavSatFix, 10 Hz: no gain.)
_FAST_TYPES = (S.IMU, S.ODOMETRY)


def _fast_decoder(schema: Schema):
    """A rosbags deserialiser for ``schema`` if it is a standard high-rate type, else None."""
    if schema.name not in _FAST_TYPES or schema.encoding != "ros2msg":
        return None
    try:
        text = schema.data.decode()
    except UnicodeDecodeError:
        return None
    if text.strip() != S.msgdef(schema.name).strip():
        return None
    store, name = S.typestore(), schema.name
    return lambda data: store.deserialize_cdr(data, name)


def _short(e: Exception, n: int = 120) -> str:
    text = str(e)
    return text if len(text) <= n else text[:n] + "..."


def _raw_image_gray(m) -> np.ndarray:
    enc = m.encoding.lower()
    h, w, step = int(m.height), int(m.width), int(m.step)
    data = (
        np.frombuffer(m.data, dtype=np.uint8)
        if isinstance(m.data, (bytes, bytearray, memoryview))
        else np.asarray(m.data, dtype=np.uint8)
    )
    channels = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(enc)
    if channels is None:
        raise _Skip(f"image encoding {m.encoding!r} not supported (mono8, rgb8, bgr8)")
    if h <= 0 or w <= 0 or step < w * channels or data.size < h * step:
        raise _Skip(f"image size {w}x{h} step {step} does not match {data.size} bytes of data")
    rows = data[: h * step].reshape(h, step)[:, : w * channels]
    if channels == 1:
        return np.ascontiguousarray(rows)
    img = rows.reshape(h, w, channels)
    code = {
        "rgb8": cv2.COLOR_RGB2GRAY,
        "bgr8": cv2.COLOR_BGR2GRAY,
        "rgba8": cv2.COLOR_RGBA2GRAY,
        "bgra8": cv2.COLOR_BGRA2GRAY,
    }[enc]
    return cv2.cvtColor(img, code)


def open_log(path: str | Path, topics: TopicsConfig | None = None, settings: ReaderSettings | None = None) -> LogReader:
    """Open and validate a log (MCAP file or ROS 2 bag directory); raises ``LogError``.

    ``topics``: the topic names (default ``TopicsConfig()``); ``settings``: frames, calibration
    defaults and topic lookup (``ReaderSettings.from_config(cfg)`` takes them from a config tree)."""
    return LogReader(path, topics=topics, settings=settings)
