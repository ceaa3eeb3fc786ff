// Native decoding of the PNG files of RGB-D datasets for kinect_slam/io/images.py: a plain shared
// library that png_native.py loads with ctypes (it is not a Python module).
//
// TUM RGB-D, ICL-NUIM, 7-Scenes and the like store every frame as two PNGs: 8-bit RGB colour and
// 16-bit grey depth. Decoding them is inflate (zlib) plus undoing the row filters, and zlib's
// inflate is most of it (teddy: 5.3 of 5.5 ms a colour image). libdeflate inflates whole buffers
// about twice as fast; this library calls it (opened with dlopen, so building needs no header
// and a machine without it keeps OpenCV's decoder) and reverses the five filters of the PNG
// specification (section 9) itself.
//
// It decodes only what it can decode exactly as libpng inside OpenCV does, and answers
// "not mine" (kDeclined) for everything else, which images.py then gives to cv2.imdecode:
//   * non-interlaced 8-bit RGB (colour type 2) and 16-bit greyscale (colour type 0);
//   * chunks IHDR first, the IDAT chunks in one run, IEND, and between them only chunks that do
//     not change the pixels (tEXt, zTXt, iTXt, tIME, pHYs); any other chunk (tRNS, gAMA, sBIT,
//     eXIf, an animation's) declines;
//   * every chunk's CRC right, the zlib stream's Adler-32 right (libdeflate checks it), exactly
//     height x (1 + row bytes) bytes inflated, every filter byte 0-4.
// So a damaged file is always OpenCV's to report. 16-bit samples come out in the machine's
// order (PNG stores them big-endian), as cv2.imdecode returns them. One thread per call; the
// caller's GIL is released by ctypes.
#include <dlfcn.h>

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <new>
#include <vector>

namespace {

enum Status { kDecoded = 0, kDeclined = 1, kTooSmall = 2, kNoMemory = -1 };

// libdeflate's interface (libdeflate.h, stable since 1.0; soname libdeflate.so.0)
typedef void* (*AllocDecompressor)();
typedef void (*FreeDecompressor)(void*);
typedef int (*ZlibDecompress)(void*, const void*, size_t, void*, size_t, size_t*);
typedef uint32_t (*Crc32)(uint32_t, const void*, size_t);

struct Deflate {
  AllocDecompressor alloc = nullptr;
  FreeDecompressor release = nullptr;
  ZlibDecompress zlib = nullptr;
  Crc32 crc32 = nullptr;
  bool ok = false;

  Deflate() {
    void* library = dlopen("libdeflate.so.0", RTLD_NOW | RTLD_LOCAL);
    if (!library) return;
    alloc = reinterpret_cast<AllocDecompressor>(dlsym(library, "libdeflate_alloc_decompressor"));
    release = reinterpret_cast<FreeDecompressor>(dlsym(library, "libdeflate_free_decompressor"));
    zlib = reinterpret_cast<ZlibDecompress>(dlsym(library, "libdeflate_zlib_decompress"));
    crc32 = reinterpret_cast<Crc32>(dlsym(library, "libdeflate_crc32"));
    ok = alloc && release && zlib && crc32;
  }
};

const Deflate& deflate() {
  static const Deflate library;  // opened once, thread-safe (C++11 static initialisation)
  return library;
}

uint32_t big_endian32(const uint8_t* p) {
  return (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | p[3];
}

bool is_chunk(const uint8_t* type, const char* name) { return std::memcmp(type, name, 4) == 0; }

// ancillary chunks that leave the pixels as they are in libpng's reading by OpenCV
bool harmless(const uint8_t* type) {
  return is_chunk(type, "tEXt") || is_chunk(type, "zTXt") || is_chunk(type, "iTXt") ||
         is_chunk(type, "tIME") || is_chunk(type, "pHYs");
}

struct Header {
  int64_t width = 0, height = 0;
  int channels = 0, bytes_per_sample = 0;
};

// The header of a PNG this library decodes; false for any other file.
bool read_header(const uint8_t* data, int64_t size, Header* header) {
  static const uint8_t kSignature[8] = {137, 80, 78, 71, 13, 10, 26, 10};
  if (size < 8 + 25 || std::memcmp(data, kSignature, 8) != 0) return false;
  const uint8_t* ihdr = data + 8;
  if (big_endian32(ihdr) != 13 || !is_chunk(ihdr + 4, "IHDR")) return false;
  const uint8_t* field = ihdr + 8;
  const int64_t width = big_endian32(field), height = big_endian32(field + 4);
  const int depth = field[8], colour = field[9];
  if (field[10] != 0 || field[11] != 0 || field[12] != 0) return false;  // deflate, filters 0-4,
                                                                          // not interlaced
  if (width < 1 || height < 1 || width > (1 << 20) || height > (1 << 20) ||
      width * height > (int64_t(1) << 28))
    return false;  // what libpng's limits might refuse is OpenCV's to say
  if (colour == 2 && depth == 8) {
    header->channels = 3, header->bytes_per_sample = 1;
  } else if (colour == 0 && depth == 16) {
    header->channels = 1, header->bytes_per_sample = 2;
  } else {
    return false;
  }
  header->width = width, header->height = height;
  return true;
}

int paeth(int a, int b, int c) {
  const int pa = std::abs(b - c), pb = std::abs(a - c), pc = std::abs(a + b - 2 * c);
  return (pa <= pb && pa <= pc) ? a : (pb <= pc ? b : c);
}

// Reverse one row's filter (PNG section 9.2) from `filtered` into `row`; `previous` is the row
// above as reconstructed (zeros for the first), kUnit the bytes of one pixel. The pixel to the
// left is kept in registers (left[]), not read back from `row`: the sub filter, the one
// OpenCV and most writers use, runs at the speed of the loads, not of store forwarding.
template <int kUnit>
bool unfilter(int type, const uint8_t* filtered, const uint8_t* previous, uint8_t* row,
              int64_t bytes) {
  uint8_t left[kUnit] = {0}, corner[kUnit] = {0};
  switch (type) {
    case 0:
      std::memcpy(row, filtered, size_t(bytes));
      return true;
    case 1:
      for (int64_t i = 0; i < bytes; i += kUnit)
        for (int k = 0; k < kUnit; ++k) row[i + k] = left[k] = uint8_t(left[k] + filtered[i + k]);
      return true;
    case 2:
      for (int64_t i = 0; i < bytes; ++i) row[i] = uint8_t(filtered[i] + previous[i]);
      return true;
    case 3:
      for (int64_t i = 0; i < bytes; i += kUnit)
        for (int k = 0; k < kUnit; ++k)
          row[i + k] = left[k] =
              uint8_t(filtered[i + k] + ((int(left[k]) + previous[i + k]) >> 1));
      return true;
    case 4:
      for (int64_t i = 0; i < bytes; i += kUnit)
        for (int k = 0; k < kUnit; ++k) {
          const uint8_t above = previous[i + k];
          row[i + k] = left[k] = uint8_t(filtered[i + k] + paeth(left[k], above, corner[k]));
          corner[k] = above;
        }
      return true;
    default:
      return false;
  }
}

// The compressed image data of a well-formed file: a pointer into it when there is one IDAT
// chunk, else `joined`; false when a chunk, its order or a CRC is not as the header lists.
bool image_data(const uint8_t* data, int64_t size, const Deflate& library,
                std::vector<uint8_t>* joined, const uint8_t** stream, int64_t* length) {
  int64_t at = 8, idat_chunks = 0;
  bool idat_ended = false;
  const uint8_t* first = nullptr;
  int64_t first_length = 0;
  while (true) {
    if (size - at < 12) return false;  // no IEND
    const int64_t n = big_endian32(data + at);
    const uint8_t* type = data + at + 4;
    if (n > size - at - 12) return false;
    const uint8_t* body = type + 4;
    if (library.crc32(0, type, size_t(n + 4)) != big_endian32(body + n)) return false;
    if (at == 8) {
      if (!is_chunk(type, "IHDR")) return false;
    } else if (is_chunk(type, "IDAT")) {
      if (idat_ended) return false;  // libpng: IDATs must be consecutive
      if (idat_chunks++ == 0) first = body, first_length = n;
      if (idat_chunks == 2) joined->assign(first, first + first_length);
      if (idat_chunks >= 2) joined->insert(joined->end(), body, body + n);
    } else if (is_chunk(type, "IEND")) {
      if (!idat_chunks) return false;
      break;
    } else if (harmless(type)) {
      idat_ended = idat_chunks > 0;
    } else {
      return false;
    }
    at += n + 12;
  }
  if (idat_chunks == 1) {
    *stream = first, *length = first_length;
  } else {
    *stream = joined->data(), *length = int64_t(joined->size());
  }
  return true;
}

int decode(const uint8_t* data, int64_t size, const Header& header, uint8_t* out) {
  const Deflate& library = deflate();
  if (!library.ok) return kDeclined;
  const int64_t unit = header.channels * header.bytes_per_sample;
  const int64_t bytes = header.width * unit;
  const int64_t raw_size = header.height * (bytes + 1);
  thread_local std::vector<uint8_t> joined, raw;  // kept between calls: no page faults each time
  const uint8_t* stream = nullptr;
  int64_t length = 0;
  if (!image_data(data, size, library, &joined, &stream, &length)) return kDeclined;
  raw.resize(size_t(raw_size));
  void* decompressor = library.alloc();
  if (!decompressor) return kNoMemory;
  size_t produced = 0;
  const int result = library.zlib(decompressor, stream, size_t(length), raw.data(),
                                  size_t(raw_size), &produced);
  library.release(decompressor);
  if (result != 0 || int64_t(produced) != raw_size) return kDeclined;
  // 8-bit rows are reconstructed in place in `out`; 16-bit ones in two rows of `scratch` (the
  // filters work on the big-endian bytes), then swapped into `out` while they are in cache
  const bool wide = header.bytes_per_sample == 2;
  std::vector<uint8_t> scratch(size_t(bytes) * (wide ? 3 : 1), 0);  // zeros: above the first row
  const uint8_t* previous = scratch.data();
  for (int64_t y = 0; y < header.height; ++y) {
    const uint8_t* filtered = raw.data() + y * (bytes + 1);
    uint8_t* row = wide ? scratch.data() + bytes * (1 + (y & 1)) : out + y * bytes;
    const bool done = unit == 3 ? unfilter<3>(filtered[0], filtered + 1, previous, row, bytes)
                                : unfilter<2>(filtered[0], filtered + 1, previous, row, bytes);
    if (!done) return kDeclined;
    if (wide) {  // big-endian samples into the machine's order
      uint8_t* target = out + y * bytes;
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_BIG_ENDIAN__
      std::memcpy(target, row, size_t(bytes));
#else
      for (int64_t i = 0; i < bytes; i += 2) target[i] = row[i + 1], target[i + 1] = row[i];
#endif
    }
    previous = row;
  }
  return kDecoded;
}

}  // namespace

extern "C" {

int ks_png_abi() { return 1; }

// 1 when libdeflate could be opened (without it every call declines).
int ks_png_available() { return deflate().ok ? 1 : 0; }

// Decode the PNG file `data` (`size` bytes) into `out` (`capacity` bytes, C order: rows of
// width x channels samples of 1 or 2 bytes). shape receives (height, width, channels,
// bytes a sample) of a file this library decodes. Returns 0 when decoded; 1 when the file is
// not one it decodes (see above: OpenCV's then); 2 when `out` is null or too small (shape is
// set: call again with room for it); -1 when out of memory.
int ks_png_decode(const uint8_t* data, int64_t size, uint8_t* out, int64_t capacity,
                  int64_t* shape) {
  Header header;
  if (!data || !read_header(data, size, &header)) return kDeclined;
  shape[0] = header.height, shape[1] = header.width, shape[2] = header.channels;
  shape[3] = header.bytes_per_sample;
  const int64_t needed = header.height * header.width * header.channels *
                         header.bytes_per_sample;
  if (!out || capacity < needed) return kTooSmall;
  try {
    return decode(data, size, header, out);
  } catch (const std::bad_alloc&) {
    return kNoMemory;
  }
}

}  // extern "C"
