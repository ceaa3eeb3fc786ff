"""A ROS 1 bag without a usable index, read by a scan of its chunks (what `rosbag reindex`
recovers, without writing a copy).

`rosbag record` writes the index (connections, chunk infos) at the end of the file when it
closes it, and the bag header's `index_pos` then points there. A recording that was killed
leaves index_pos 0; a copy cut short points past the end, or into a part of the index; rosbags
refuses all of them. Every chunk still holds what the index would have said: its connection
records and its messages, each after its own record header. UnindexedReader reads the file
from the start, record after record (each chunk decompressed once, here), and fills the
structures rosbags' Reader builds from an index (connections, chunks, indexes, chunk infos),
so that rosbags' reading of messages, AnyReader's typestore and ChunksAhead work on it as on
an indexed bag.

The scan ends at the first record that does not fit in the file or does not parse (a tail of
zeros, as a power loss leaves): a chunk cut short is lost with its messages, as is one that
does not decompress; `lost_bytes` says how much of the file was not read. Connection records
outside the chunks (an index section, even a part of one) name connections too, so the
messages of a connection whose first chunk is lost are read when the index still names it;
otherwise they are counted (`messages_lost`), not read.

A scan is kept by whoever opened the bag (`scan`) and handed to the next opening (a bag is
opened for its first pass and again for playback): it is not repeated, and the positions of
the messages stay those of the first pass even if a chunk no longer decompresses (ChunksAhead
then stands in for its messages, as for an indexed bag).

It relies on rosbags' record types (rosbags.rosbag1.reader), as chunks.py does; another rosbags
that has them elsewhere keeps refusing such a bag, in one line (bag.py).
"""
from __future__ import annotations

import io
import logging
import os
from collections import defaultdict

from rosbags.rosbag1.reader import (Chunk, ChunkInfo, Connection, ConnectionExtRosbag1, Header,
                                    IndexData, MessageDefinition, MessageDefinitionFormat,
                                    Reader, ReaderError, RecordType, decompressors, normalize,
                                    normalize_msgtype, read_uint32)

log = logging.getLogger(__name__)

MAGIC = b'#ROSBAG V2.0\n'


def index_position(path) -> int | None:
    """The bag header's index_pos of the ROS 1 bag at `path` (0: not indexed), None when it
    is no ROS 1 bag or its header cannot be read."""
    try:
        with open(path, 'rb') as handle:
            if handle.read(len(MAGIC)) != MAGIC:
                return None
            return Header.read(handle, RecordType.BAGHEADER).get_uint64('index_pos')
    except (OSError, ReaderError):
        return None


class Scan:
    """What a scan found: connections (without their owner), chunks, indexes, chunk infos,
    and what it could not read."""

    def __init__(self):
        self.connections: dict[int, tuple] = {}
        self.chunks: dict[int, Chunk] = {}
        self.indexes: dict[int, list[IndexData]] = {}
        self.chunk_infos: list[ChunkInfo] = []
        self.chunks_read = self.chunks_lost = self.messages_lost = self.lost_bytes = 0

    def fill(self, reader: Reader) -> None:
        """Give `reader` the structures rosbags' open() builds from an index (copies: its
        close() clears them)."""
        reader.indexes = {key: list(entries) for key, entries in self.indexes.items()}
        reader.connections = [Connection(*fields[:5], len(reader.indexes[key]), fields[6],
                                         reader) for key, fields in self.connections.items()]
        reader.chunks, reader.chunk_infos = dict(self.chunks), list(self.chunk_infos)


class UnindexedReader(Reader):
    """rosbags' ROS 1 Reader for a bag whose index is missing, cut off or damaged (see the
    module). scan: an earlier opening's (reused as it is), else one is made at open()."""

    def __init__(self, path, scan: Scan | None = None):
        super().__init__(path)
        self.scan = scan

    def open(self) -> None:
        if self.bio is not None:
            raise ReaderError('Reader is already open.')
        self.bio = self.path.open('rb')
        try:
            if self.scan is None:
                self.scan = self._scan(os.fstat(self.bio.fileno()).st_size)
            self.scan.fill(self)
        except BaseException:
            self.close()
            raise

    def _scan(self, size: int) -> Scan:
        scan, bio = Scan(), self.bio
        if bio.read(len(MAGIC)) != MAGIC:
            raise ReaderError('File magic is invalid.')
        Header.read(bio, RecordType.BAGHEADER)
        bio.seek(read_uint32(bio), os.SEEK_CUR)  # the header's padding
        found: list[tuple[int, IndexData]] = []  # (connection, message) of every chunk read
        end = bio.tell()  # of the last record read in full
        while end < size:
            try:
                header = Header.read(bio)
                op = header.get_uint8('op')
                datasize = read_uint32(bio)
            except ReaderError:  # a record header cut short, or not one (zeros)
                break
            datapos = bio.tell()
            if datapos + datasize > size:  # its data cut short
                scan.chunks_lost += op == RecordType.CHUNK
                break
            data = bio.read(datasize)
            if op == RecordType.CHUNK:
                if self._chunk(scan, end, header, datapos, data, found):
                    scan.chunks_read += 1
                else:
                    scan.chunks_lost += 1
            elif op == RecordType.CONNECTION:  # an index section's (or a part of one)
                try:  # its data (the fields) as _connection reads it: after their length
                    scan.connections.setdefault(*self._connection(
                        header, io.BytesIO(datasize.to_bytes(4, 'little') + data)))
                except ReaderError:
                    break
            end = datapos + datasize  # index data and chunk info records: not needed
        scan.lost_bytes = size - end
        indexes: dict[int, list[IndexData]] = defaultdict(list)
        for key, entry in found:
            if key in scan.connections:
                indexes[key].append(entry)
            else:  # its connection record was in a chunk that is lost
                scan.messages_lost += 1
        scan.indexes = {key: sorted(indexes[key]) for key in scan.connections}
        return scan

    def _chunk(self, scan: Scan, position: int, header: Header, datapos: int, raw: bytes,
               found: list) -> bool:
        """Index the messages of the chunk at `position` and learn its connections; False
        when it does not decompress or its records do not parse (nothing of it is kept)."""
        try:
            chunk = Chunk(len(raw), datapos, decompressors[header.get_string('compression')])
            data = io.BytesIO(chunk.decompressor(raw))
        except Exception as error:  # noqa: BLE001 - bz2: OSError, lz4: RuntimeError, KeyError
            log.warning('%s: chunk at byte %d does not decompress (%s: %s): skipped',
                        self.path.name, position, type(error).__name__, error)
            return False
        messages: list[tuple[int, IndexData]] = []
        learnt: dict[int, tuple] = {}
        length = len(data.getbuffer())
        try:
            while data.tell() < length:
                offset = data.tell()
                record = Header.read(data)
                op = record.get_uint8('op')
                if op == RecordType.CONNECTION:
                    key, fields = self._connection(record, data)
                    learnt.setdefault(key, fields)
                    continue
                datasize = read_uint32(data)
                if op == RecordType.MSGDATA:
                    messages.append((record.get_uint32('conn'),
                                     IndexData(record.get_time('time'), position, offset)))
                data.seek(datasize, os.SEEK_CUR)
                if data.tell() > length:
                    raise ReaderError('a record runs past the end of its chunk')
        except ReaderError as error:
            log.warning('%s: chunk at byte %d does not parse (%s): skipped', self.path.name,
                        position, error)
            return False
        for key, fields in learnt.items():
            scan.connections.setdefault(key, fields)
        found += messages
        scan.chunks[position] = chunk
        if messages:
            counts: dict[int, int] = defaultdict(int)
            for key, _ in messages:
                counts[key] += 1
            times = [entry.time for _, entry in messages]
            scan.chunk_infos.append(ChunkInfo(position, min(times), max(times) + 1,
                                              dict(counts)))
        return True

    @staticmethod
    def _connection(header: Header, data: io.BytesIO) -> tuple[int, tuple]:
        """A connection record (its header read, its data next in `data`): its id and the
        fields of rosbags' Connection but the count and the owner."""
        fields = Header.read(data)
        callerid = fields.get_string('callerid') if 'callerid' in fields else None
        latching = fields.get_string('latching') if 'latching' in fields else None
        key = header.get_uint32('conn')
        return key, (key, normalize(header.get_string('topic')),
                     normalize_msgtype(fields.get_string('type')),
                     MessageDefinition(MessageDefinitionFormat.MSG,
                                       fields.get_string('message_definition')),
                     fields.get_string('md5sum'), 0,
                     ConnectionExtRosbag1(callerid, int(latching) if latching else None))
