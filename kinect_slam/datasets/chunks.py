"""Compressed ROS 1 bag chunks decompressed ahead of rosbags' reader, on a pool of threads.

rosbags reads a ROS 1 bag chunk by chunk and decompresses each one when its first message is
wanted, on the reading thread. A bz2 chunk of a TUM bag costs about 60 ms of CPU per frame it
holds, more than tracking the frame, and CPython's bz2 and lz4 release the GIL while they
work, so the chunks the reader will want next can be decompressed meanwhile on other threads.
ChunksAhead computes that order from the bag's index (the order rosbags merges the selected
connections' entries in) and puts a decompressor in front of rosbags' own for each chunk; a
chunk asked for out of that order is decompressed as before.

A ChunkCache carries decompressed chunks from one pass over a bag to the next: BagSequence's
opening pass (header stamps, tf) keeps the first chunks, up to a byte budget, and playback
takes them from there instead of decompressing them a second time.

A chunk that does not decompress (damaged: bz2 checks a CRC; lz4 only its framing) would end
rosbags' reading of the whole bag. ChunksAhead hands rosbags a stand-in instead: at each offset
the bag's index gives for the chunk's messages, a message record with the same connection and
time and no data. The reader goes on; `damage(connection, time)` names the chunk and the error
of each such message, so the bag's frames in it are skipped and counted, the others read.
"""
from __future__ import annotations

import concurrent.futures
import heapq
import logging
import os
import struct
import threading
from typing import Callable, Collection

from rosbags.rosbag1 import Reader as Rosbag1Reader

log = logging.getLogger(__name__)

try:  # rosbags' own decompressor of uncompressed chunks: nothing to do ahead for those
    from rosbags.rosbag1.reader import Compression, decompressors
    _UNCOMPRESSED = decompressors[Compression.NONE.value]
except (ImportError, AttributeError, KeyError):
    _UNCOMPRESSED = None


class ChunkCache:
    """Decompressed chunks of one bag file by chunk position, at most max_bytes of them.

    Chunks are kept in the order they are offered while they fit, and given out once (take):
    a pass that reads the bag from its start finds the first ones ready. The cache empties
    itself when the file is not the one it was filled from (size, mtime, inode, device).
    """

    def __init__(self, max_bytes: int):
        self.max_bytes, self.bytes = max_bytes, 0
        self._chunks: dict[int, bytes] = {}
        self._damaged: set[int] = set()  # chunks found damaged (said once, not every pass)
        self._file: tuple | None = None
        self._lock = threading.Lock()

    def bind(self, path) -> None:
        """The cache is for `path` as it is now; what was kept of another file or an earlier
        state of it is dropped."""
        status = os.stat(path)
        identity = (status.st_size, status.st_mtime_ns, status.st_ino, status.st_dev)
        with self._lock:
            if self._file != identity:
                self._chunks.clear()
                self._damaged.clear()
                self.bytes = 0
            self._file = identity

    def first_damage(self, chunk: int) -> bool:
        """True the first time `chunk` of the bound file is found damaged."""
        with self._lock:
            first = chunk not in self._damaged
            self._damaged.add(chunk)
            return first

    def offer(self, chunk: int, data: bytes) -> None:
        with self._lock:
            if chunk not in self._chunks and self.bytes + len(data) <= self.max_bytes:
                self._chunks[chunk] = data
                self.bytes += len(data)

    def has(self, chunk: int) -> bool:
        with self._lock:
            return chunk in self._chunks

    def take(self, chunk: int) -> bytes | None:
        with self._lock:
            data = self._chunks.pop(chunk, None)
            if data is not None:
                self.bytes -= len(data)
            return data

    def clear(self) -> None:
        with self._lock:
            self._chunks.clear()
            self.bytes = 0


class ChunksAhead:
    """Context manager: while active, `connections`' chunks are decompressed `ahead` chunks
    ahead of the reader on `workers` threads. Bags other than compressed ROS 1 ones are left
    alone.

    cache (a ChunkCache): chunks it holds are taken from it and not decompressed, and what
    the pass did not take is dropped at its end; with fill, the chunks decompressed are
    offered to it instead (for the next pass)."""

    def __init__(self, connections: Collection, workers: int = 2, ahead: int = 4,
                 cache: ChunkCache | None = None, fill: bool = False):
        self.workers, self.ahead = workers, ahead
        self.cache, self.fill = cache, fill
        self._plans: list[_Plan] = []
        owners: dict[int, tuple[Rosbag1Reader, list]] = {}
        for connection in connections:
            owner = getattr(connection, 'owner', None)
            if isinstance(owner, Rosbag1Reader):
                owners.setdefault(id(owner), (owner, []))[1].append(connection)
        for reader, chosen in owners.values():
            plan = _Plan.of(reader, chosen)
            if plan is not None:
                plan.cache, plan.fill = cache, fill
                self._plans.append(plan)
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None

    def __enter__(self) -> 'ChunksAhead':
        if self._plans:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                self.workers, thread_name_prefix='kinect_slam-bag-chunks')
            for plan in list(self._plans):
                try:
                    if plan.cache is not None:
                        plan.cache.bind(plan.reader.path)
                    plan.start(self._pool, self.ahead)
                except OSError:  # the bag cannot be opened a second time: read as rosbags does
                    plan.stop()
                    self._plans.remove(plan)
        return self

    def damage(self, connection, time_ns: int) -> str:
        """Why the message of `connection` at `time_ns` has no data ('' when it was read)."""
        for plan in self._plans:
            if plan.reader is getattr(connection, 'owner', None):
                return plan.damaged.get((connection.id, time_ns), '')
        return ''

    def __exit__(self, *exc) -> None:
        if self.cache is not None and not self.fill:
            self.cache.clear()
        for plan in self._plans:
            plan.stop()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        for plan in self._plans:
            plan.close()


class _Plan:
    """One reader's chunks in reading order, their futures, and rosbags' chunk records."""

    def __init__(self, reader: Rosbag1Reader, order: list[int]):
        self.reader, self.order = reader, order
        self.position = {chunk: n for n, chunk in enumerate(order)}
        self.original = {chunk: reader.chunks[chunk] for chunk in order}
        self.futures: dict[int, concurrent.futures.Future] = {}
        self.damaged: dict[tuple[int, int], str] = {}  # (connection id, time) -> why
        self.submitted = 0
        self.lock = threading.Lock()
        self.pool = None
        self.fd: int | None = None
        self.cache: ChunkCache | None = None
        self.fill = False

    @classmethod
    def of(cls, reader: Rosbag1Reader, connections: list) -> '_Plan | None':
        try:
            chunks, indexes = reader.chunks, reader.indexes
            order: list[int] = []
            for entry in heapq.merge(*(indexes[c.id] for c in connections)):
                if not order or order[-1] != entry.chunk_pos:
                    order.append(entry.chunk_pos)
            order = list(dict.fromkeys(order))  # a chunk read again later is read inline
            compressed = any(chunks[c].decompressor is not _UNCOMPRESSED for c in order)
            path = os.fspath(reader.path)
        except (AttributeError, KeyError, TypeError):  # another rosbags: read as it reads
            return None
        if not order or not compressed or _UNCOMPRESSED is None or not os.path.isfile(path):
            return None
        return cls(reader, order)

    def start(self, pool, ahead: int) -> None:
        self.fd = os.open(self.reader.path, os.O_RDONLY)
        self.pool, self.ahead = pool, ahead
        for chunk, record in self.original.items():
            self.reader.chunks[chunk] = record._replace(
                decompressor=_Redirect(self, chunk, record.decompressor))
        self._submit_until(ahead)

    def stop(self) -> None:
        for chunk, record in self.original.items():
            self.reader.chunks[chunk] = record
        with self.lock:
            for future in self.futures.values():
                future.cancel()

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def _submit_until(self, end: int) -> None:
        with self.lock:
            while self.submitted < min(end, len(self.order)):
                chunk = self.order[self.submitted]
                if self.cache is None or self.fill or not self.cache.has(chunk):
                    self.futures[chunk] = self.pool.submit(self._decompress, chunk)
                self.submitted += 1

    def _decompress(self, chunk: int) -> bytes:
        record = self.original[chunk]
        raw = os.pread(self.fd, record.datasize, record.datapos)
        if len(raw) != record.datasize:
            raise OSError(f'chunk at {chunk}: {len(raw)} of {record.datasize} bytes')
        return record.decompressor(raw)

    def take(self, chunk: int, raw: bytes, decompress: Callable[[bytes], bytes]) -> bytes:
        """The reader wants `chunk` (its compressed bytes `raw`): the pool's result, else
        decompressed here; a stand-in when it does not decompress."""
        with self.lock:
            future = self.futures.pop(chunk, None)
        self._submit_until(self.position[chunk] + 1 + self.ahead)
        kept = None if self.cache is None or self.fill else self.cache.take(chunk)
        if kept is not None:
            return kept
        try:
            if future is None or future.cancelled():
                data = decompress(raw)
            else:
                data = future.result()
        except Exception as error:  # noqa: BLE001 - bz2: OSError, lz4: RuntimeError, ...
            return self._stand_in(chunk, f'{type(error).__name__}: {error}')
        if self.fill and self.cache is not None:
            self.cache.offer(chunk, data)
        return data

    def _stand_in(self, chunk: int, error: str) -> bytes:
        """Empty message records where the index has the chunk's messages."""
        entries = sorted((entry.offset, connection, entry.time)
                         for connection, index in self.reader.indexes.items()
                         for entry in index if entry.chunk_pos == chunk)
        why = f'chunk at byte {chunk} of the bag is damaged ({error})'
        if self.cache is None or self.cache.first_damage(chunk):  # once, not every pass
            log.warning('%s: %s: %d message(s) in it skipped', self.reader.path.name, why,
                        len(entries))
        data = bytearray(entries[-1][0] + _RECORD_BYTES if entries else 0)
        for offset, connection, time_ns in entries:
            data[offset:offset + _RECORD_BYTES] = _empty_record(connection, time_ns)
            self.damaged[(connection, time_ns)] = why
        return bytes(data)


def _field(name: bytes, value: bytes) -> bytes:
    return struct.pack('<I', len(name) + 1 + len(value)) + name + b'=' + value


def _empty_record(connection: int, time_ns: int) -> bytes:
    """A ROS 1 message data record (op 2) without data, as rosbags reads it."""
    header = (_field(b'op', b'\x02') + _field(b'conn', struct.pack('<I', connection))
              + _field(b'time', struct.pack('<II', *divmod(time_ns, 1_000_000_000))))
    return struct.pack('<I', len(header)) + header + struct.pack('<I', 0)


_RECORD_BYTES = len(_empty_record(0, 0))  # a real message record is no smaller


class _Redirect:
    """A chunk record's decompressor while ChunksAhead is active."""

    def __init__(self, plan: _Plan, chunk: int, decompress: Callable[[bytes], bytes]):
        self.plan, self.chunk, self.decompress = plan, chunk, decompress

    def __call__(self, raw: bytes) -> bytes:
        return self.plan.take(self.chunk, raw, self.decompress)
