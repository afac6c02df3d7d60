"""A pre-check of binary USD (crate, ``.usdc``) layers before usd-core opens them.

usd-core trusts the counts a crate file declares: an array whose header claims more elements than the file holds
(or a compressed array claiming billions) is allocated as declared, and a corrupt count can crash the process.
``check_crate`` reads only the file's table of contents, the count fields of its structural sections and the
header of every array value (a few bytes each, by seeking) and refuses the layer, with an AssetError naming it,
when

* a structural section (tokens, strings, fields, field sets, paths, specs) declares more entries than its bytes
  can encode (LZ4 expands at most 255 x, the integer coding at most 4 values per byte) or than the byte budget,
* an uncompressed array or vector value claims more elements than the file holds after it,
* any array value would take more than the budget's max_asset_bytes in memory, or more than 4 x the point limit
  elements (a mesh's face-vertex indices are the largest legitimate array),
* the layout is inconsistent (offsets outside the file, unknown structure).

Dictionaries, list ops and time samples are not walked (only arrays read at the default time are loaded).
This narrows what a hostile file can make usd-core do but does not make usd-core safe against every malformed
file: a service should still open USD from strangers in a child process with resource limits.
"""

from __future__ import annotations

import struct
from typing import BinaryIO

from hairlook.errors import AssetError

CRATE_MAGIC = b"PXR-USDC"

# Array value types (crateDataTypes.h): type enum -> (bytes per stored element, bytes per element in memory).
_ARRAY_TYPES: dict[int, tuple[int, int]] = {
    1: (1, 1), 2: (1, 1), 3: (4, 4), 4: (4, 4), 5: (8, 8), 6: (8, 8), 7: (2, 2), 8: (4, 4), 9: (8, 8),
    10: (4, 32), 11: (4, 8), 12: (4, 96), 13: (32, 32), 14: (72, 72), 15: (128, 128), 16: (32, 32),
    17: (16, 16), 18: (8, 8), 19: (16, 16), 20: (8, 8), 21: (4, 4), 22: (8, 8), 23: (24, 24), 24: (12, 12),
    25: (6, 6), 26: (12, 12), 27: (32, 32), 28: (16, 16), 29: (8, 8), 30: (16, 16), 56: (8, 8),
}
# Vector value types: std::vector<T> written as uint64 count + elements (stored size, memory size).
_VECTOR_TYPES: dict[int, tuple[int, int]] = {40: (4, 8), 41: (4, 8), 48: (8, 8), 49: (16, 16), 50: (4, 32)}
_MIN_COMPRESSED = 16          # arrays shorter than this are stored raw even when flagged compressed
_LZ4_MAX_RATIO = 255
_INTS_PER_BYTE = 4            # the integer coding spends at least 2 bits per value


class _Reader:
    def __init__(self, f: BinaryIO, start: int, size: int, name: str):
        self.f, self.start, self.size, self.name = f, start, size, name

    def fail(self, msg: str) -> AssetError:
        return AssetError(f"{self.name}: refused USD crate file: {msg}")

    def read(self, offset: int, n: int) -> bytes:
        if offset < 0 or n < 0 or offset + n > self.size:
            raise self.fail(f"a structure at byte {offset} (+{n}) lies outside the file ({self.size} bytes)")
        self.f.seek(self.start + offset)
        data = self.f.read(n)
        if len(data) != n:
            raise self.fail(f"short read at byte {offset}")
        return data

    def u64(self, offset: int) -> int:
        return struct.unpack("<Q", self.read(offset, 8))[0]

    def u32(self, offset: int) -> int:
        return struct.unpack("<I", self.read(offset, 4))[0]


def _lz4_block(src: bytes, max_out: int, fail) -> bytes:
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        tok = src[i]
        i += 1
        lit = tok >> 4
        if lit == 15:
            while True:
                if i >= n:
                    raise fail("truncated LZ4 data")
                b = src[i]
                i += 1
                lit += b
                if b != 255:
                    break
        if i + lit > n or len(out) + lit > max_out:
            raise fail("LZ4 data longer than declared")
        out += src[i:i + lit]
        i += lit
        if i >= n:
            break
        if i + 2 > n:
            raise fail("truncated LZ4 data")
        off = src[i] | (src[i + 1] << 8)
        i += 2
        ml = tok & 15
        if ml == 15:
            while True:
                if i >= n:
                    raise fail("truncated LZ4 data")
                b = src[i]
                i += 1
                ml += b
                if b != 255:
                    break
        ml += 4
        if off == 0 or off > len(out) or len(out) + ml > max_out:
            raise fail("inconsistent LZ4 data")
        begin = len(out) - off
        if off >= ml:
            out += out[begin:begin + ml]
        else:
            for k in range(ml):
                out.append(out[begin + k])
    return bytes(out)


def _decompress(buf: bytes, max_out: int, fail) -> bytes:
    """TfFastCompression: one byte of chunk count (0: a single LZ4 block), then [int32 size, LZ4 block]..."""
    if not buf:
        raise fail("empty compressed block")
    chunks = buf[0]
    if chunks == 0:
        return _lz4_block(buf[1:], max_out, fail)
    out, p = bytearray(), 1
    for _ in range(chunks):
        if p + 4 > len(buf):
            raise fail("truncated compressed block")
        size = struct.unpack_from("<i", buf, p)[0]
        p += 4
        if size < 0 or p + size > len(buf):
            raise fail("inconsistent compressed block")
        out += _lz4_block(buf[p:p + size], max_out - len(out), fail)
        p += size
    return bytes(out)


def check_crate(f: BinaryIO, name: str, max_bytes: int, max_elements: int, start: int = 0,
                size: int | None = None) -> None:
    """Check the crate layer stored in ``f`` at [start, start + size) (see the module docstring); raises
    AssetError. ``max_bytes``: memory one array value may take; ``max_elements``: elements of one array."""
    if size is None:
        f.seek(0, 2)
        size = f.tell() - start
    r = _Reader(f, start, size, name)
    boot = r.read(0, 24)
    if boot[:8] != CRATE_MAGIC:
        raise r.fail("bad magic")
    version = tuple(boot[8:11])
    toc = struct.unpack_from("<q", boot, 16)[0]
    n_sections = r.u64(toc)
    if n_sections > 64:
        raise r.fail(f"{n_sections} sections in the table of contents")
    sections: dict[str, tuple[int, int]] = {}
    for k in range(n_sections):
        raw = r.read(toc + 8 + 32 * k, 32)
        sname = raw[:16].split(b"\0", 1)[0].decode("ascii", "replace")
        s_start, s_size = struct.unpack_from("<qq", raw, 16)
        if s_start < 0 or s_size < 0 or s_start + s_size > size:
            raise r.fail(f"section {sname} [{s_start}, +{s_size}) lies outside the file")
        sections[sname] = (s_start, s_size)

    def plausible(count: int, nbytes: int, elem_mem: int, what: str) -> None:
        # entries an encoded block of nbytes can hold, and the memory they take
        if count > _LZ4_MAX_RATIO * _INTS_PER_BYTE * nbytes + 1024:
            raise r.fail(f"{what} declares {count} entries, more than its {nbytes} bytes can encode")
        if count * elem_mem > max_bytes:
            raise r.fail(f"{what} declares {count} entries ({count * elem_mem} bytes in memory), more than the "
                         f"limit of {max_bytes} bytes (HAIRLOOK_MAX_ASSET_BYTES)")

    compressed_layout = version >= (0, 4, 0)
    for sname, count_bytes in (("TOKENS", 8), ("STRINGS", 4), ("FIELDS", 16), ("FIELDSETS", 4), ("PATHS", 12),
                               ("SPECS", 12)):
        if sname not in sections:
            continue
        s_start, s_size = sections[sname]
        if s_size < 8:
            continue
        count = r.u64(s_start)
        if sname == "TOKENS" and compressed_layout:
            raw_size, comp_size = r.u64(s_start + 8), r.u64(s_start + 16)
            if comp_size > s_size or raw_size > _LZ4_MAX_RATIO * comp_size + 64 or raw_size > max_bytes \
                    or count > raw_size + 1:
                raise r.fail(f"token section declares {count} tokens in {raw_size} bytes from {comp_size} "
                             f"compressed bytes (section of {s_size} bytes)")
        elif sname == "STRINGS" or not compressed_layout:
            if 8 + count * count_bytes > s_size and sname == "STRINGS":
                raise r.fail(f"string section declares {count} entries in {s_size} bytes")
            plausible(count, s_size, 16, f"section {sname}")
        else:
            plausible(count, s_size, 16, f"section {sname}")

    if "FIELDS" not in sections:
        return
    f_start, f_size = sections["FIELDS"]
    n_fields = r.u64(f_start)
    reps: list[int] = []
    if compressed_layout:
        comp = r.u64(f_start + 8)
        if comp > f_size:
            raise r.fail("field section's token indices are larger than the section")
        p = f_start + 16 + comp
        reps_size = r.u64(p)
        if reps_size > f_size or n_fields * 8 > max_bytes:
            raise r.fail(f"field section declares {n_fields} fields in {f_size} bytes")
        raw = _decompress(r.read(p + 8, reps_size), n_fields * 8, r.fail)
        if len(raw) != n_fields * 8:
            raise r.fail(f"field section holds {len(raw) // 8} value records, {n_fields} declared")
        reps = list(struct.unpack(f"<{n_fields}Q", raw))
    else:
        if 8 + 16 * n_fields > f_size:
            raise r.fail(f"field section declares {n_fields} fields in {f_size} bytes")
        raw = r.read(f_start + 8, 16 * n_fields)
        reps = [struct.unpack_from("<Q", raw, 16 * k + 8)[0] for k in range(n_fields)]

    wide_counts = version >= (0, 7, 0)
    for rep in set(reps):
        is_array, inlined, compressed = rep >> 63 & 1, rep >> 62 & 1, rep >> 61 & 1
        typ, payload = (rep >> 48) & 0xFF, rep & ((1 << 48) - 1)
        if inlined:
            continue
        if is_array and typ in _ARRAY_TYPES:
            stored, mem = _ARRAY_TYPES[typ]
            p = payload + (4 if version < (0, 5, 0) else 0)          # old files: a rank before the count
            count = r.u64(p) if wide_counts else r.u32(p)
            data = p + (8 if wide_counts else 4)
            left = size - data
            if count > max_elements or count * mem > max_bytes:
                raise r.fail(f"an array value declares {count} elements ({count * mem} bytes in memory); allowed "
                             f"at most {max_elements} elements and {max_bytes} bytes")
            if (not compressed or count < _MIN_COMPRESSED) and count * stored > left:
                raise r.fail(f"an array value declares {count} elements of {stored} bytes but only {left} bytes "
                             "follow it in the file")
            if compressed and count >= _MIN_COMPRESSED and count > _LZ4_MAX_RATIO * _INTS_PER_BYTE * left + 1024:
                raise r.fail(f"a compressed array value declares {count} elements, more than the rest of the "
                             "file can encode")
        elif not is_array and typ in _VECTOR_TYPES:
            stored, mem = _VECTOR_TYPES[typ]
            count = r.u64(payload)
            if count * stored > size - payload - 8 or count * mem > max_bytes:
                raise r.fail(f"a list value declares {count} elements but the file holds at most "
                             f"{max(size - payload - 8, 0) // stored}")
