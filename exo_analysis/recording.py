"""The one recording reader: the MCAP file check (clear errors for a missing, empty or non-MCAP
file), iterating decoded contract messages of given keys, topic counts."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

from mcap.reader import make_reader
from mcap.stream_reader import MAGIC_SIZE

from exo_ul8.errors import DecodeError, RecordingError
from exo_ul8.messages import message_type_for_key

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_UNSEEN: object = object()


def check_mcap_file(path: str | Path) -> int:
    """Size (bytes) of ``path`` if it exists and starts with the MCAP magic; RecordingError otherwise."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"recording {str(p)!r} does not exist")
    if not p.is_file():
        raise RecordingError(f"recording {str(p)!r} is not a regular file")
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(MAGIC_SIZE)
    if size == 0:
        raise RecordingError(f"recording {str(p)!r} is empty (0 bytes)")
    if len(head) < MAGIC_SIZE and MCAP_MAGIC.startswith(head):
        raise RecordingError(f"recording {str(p)!r} ends inside the MCAP magic ({size} bytes): nothing to recover")
    if head != MCAP_MAGIC:
        raise RecordingError(f"{str(p)!r} is not an MCAP file (first bytes {head[:8]!r})")
    return size


def check_mcap(path: str | Path) -> Path:
    """``path`` if it is an MCAP file; RecordingError naming it otherwise (missing, empty, not MCAP)."""
    check_mcap_file(path)
    return Path(path)


def iter_raw(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, bytes, int, int]]:
    """(topic, payload, log_time_ns, publish_time_ns) in log-time order."""
    p = check_mcap(path)
    with open(p, "rb") as f:
        try:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                yield channel.topic, message.data, message.log_time, message.publish_time
        except RecordingError:
            raise
        except Exception as e:  # the mcap library raises several types for damaged files
            raise RecordingError(f"{str(p)!r} cannot be read as MCAP ({type(e).__name__}: {e}); "
                                 f"try `exo recover {p} -o FIXED.mcap`") from None


def iter_decoded(path: str | Path, topics: list[str] | None = None, counters: dict | None = None):
    """(topic, message, log_time_ns) of every decodable contract message; bad ones are counted."""
    types: dict[str, type | None] = {}  # message_type_for_key per topic, looked up once
    for topic, data, log_time, _pub in iter_raw(path, topics):
        cls = types.get(topic, _UNSEEN)
        if cls is _UNSEEN:
            cls = types[topic] = message_type_for_key(topic)
        if cls is None:
            continue
        try:
            msg = cls.decode(data)
        except DecodeError:
            if counters is not None:
                counters["rejected"] = counters.get("rejected", 0) + 1
            continue
        yield topic, msg, log_time


def metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every MCAP Metadata record of ``path`` by name (str -> str; the last of a repeated name). Raises
    RecordingError when the file has no readable index (a recording cut by a crash keeps its messages
    readable, its metadata not: ``exo recover`` writes them again)."""
    p = check_mcap(path)
    with open(p, "rb") as f:
        try:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        except Exception as e:
            raise RecordingError(f"{str(p)!r}: no readable metadata ({type(e).__name__}: {e})") from None


def metadata_of(path: str | Path, name: str) -> dict[str, str] | None:
    """The MCAP Metadata record called ``name``, or None (also for a file without a readable index)."""
    try:
        return metadata(path).get(name)
    except RecordingError as e:
        log.debug("%s", e)
        return None


def topics_of(path: str | Path) -> dict[str, int]:
    """Message count per topic (from the summary when present)."""
    p = check_mcap(path)
    with open(p, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:
            summary = None
    if summary is None or summary.statistics is None:
        counts: dict[str, int] = {}
        for topic, *_ in iter_raw(p):
            counts[topic] = counts.get(topic, 0) + 1
        return counts
    return {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
