// Native binary-descriptor matching for kinect_slam/frontend/features.py: a plain shared library
// that match_native.py loads with ctypes (it is not a Python module). Two entry points:
// ks_match_hamming (below) and ks_match_nearest, each query row's nearest train row (the lowest
// index among equal distances, as OpenCV's brute-force match), for the place vocabulary.
//
// It computes what features.Matcher computes with OpenCV's brute-force Hamming matcher (that is
// the reference and the fallback; a test holds the two together on real frames), in one pass
// over the query x train distances instead of two OpenCV calls and the Python loops over their
// DMatch objects:
//   * for each query row its nearest train row (the lowest index among equal distances, as
//     OpenCV's batchDistance keeps the first) and the second-nearest distance (which may equal
//     the nearest from another row);
//   * Lowe's ratio test, nearest < ratio * second, in double precision;
//   * with `mutual`, a match is kept only when its query is the nearest query of its train row
//     over all queries (again the lowest index among equal distances), what OpenCV's backward
//     match of the matched train rows finds.
// Matches come out in query order with their distance. Rows are `bytes` long, a multiple of 8
// (ORB's 32); the distance is the popcount of the XOR, 64 bits at a time. It runs on one thread
// (ctypes releases the GIL).
#include <cstdint>
#include <cstring>
#include <limits>
#include <new>
#include <vector>

namespace {

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define KS_POPCNT __attribute__((target("popcnt")))
#else
#define KS_POPCNT
#endif

// The distances of query rows [first, last) to every train row, with the nearest-query column
// minima updated; popcnt is an instruction of every x86-64 CPU since 2008, the caller checks it.
template <int kWords, bool kColumns>
KS_POPCNT void scan(const uint64_t* query, const uint64_t* train, int64_t m, int64_t words,
                    int64_t i, int32_t* best, int32_t* second, int32_t* best_index,
                    int32_t* column_best, int32_t* column_index) {
  const int64_t w = kWords > 0 ? kWords : words;
  const uint64_t* q = query + i * w;
  int32_t d1 = std::numeric_limits<int32_t>::max(), d2 = d1, j1 = -1;
  for (int64_t j = 0; j < m; ++j) {
    const uint64_t* t = train + j * w;
    int32_t d = 0;
    for (int64_t k = 0; k < w; ++k) d += __builtin_popcountll(q[k] ^ t[k]);
    if (d < d2) {
      if (d < d1) {
        d2 = d1;
        d1 = d;
        j1 = static_cast<int32_t>(j);
      } else {
        d2 = d;
      }
    }
    if (kColumns && d < column_best[j]) {
      column_best[j] = d;
      column_index[j] = static_cast<int32_t>(i);
    }
  }
  best[i] = d1;
  second[i] = d2;
  best_index[i] = j1;
}

// The n x m scan of whole descriptor arrays: copied into 64-bit words (rows need not be
// aligned), then each query row's nearest and second distances and, with kColumns, each train
// row's nearest query.
template <bool kColumns>
void ScanAll(const uint8_t* query_bytes, int64_t n, const uint8_t* train_bytes, int64_t m,
             int64_t bytes, std::vector<int32_t>* best, std::vector<int32_t>* second,
             std::vector<int32_t>* best_index, std::vector<int32_t>* column_best,
             std::vector<int32_t>* column_index) {
  const int64_t words = bytes / 8;
  std::vector<uint64_t> query(n * words), train(m * words);
  std::memcpy(query.data(), query_bytes, n * bytes);
  std::memcpy(train.data(), train_bytes, m * bytes);
  best->assign(n, 0);
  second->assign(n, 0);
  best_index->assign(n, -1);
  if (kColumns) {
    column_best->assign(m, std::numeric_limits<int32_t>::max());
    column_index->assign(m, -1);
  }
  int32_t* columns_best = kColumns ? column_best->data() : nullptr;
  int32_t* columns_index = kColumns ? column_index->data() : nullptr;
  for (int64_t i = 0; i < n; ++i) {
    if (words == 4) {
      scan<4, kColumns>(query.data(), train.data(), m, words, i, best->data(), second->data(),
                        best_index->data(), columns_best, columns_index);
    } else {
      scan<0, kColumns>(query.data(), train.data(), m, words, i, best->data(), second->data(),
                        best_index->data(), columns_best, columns_index);
    }
  }
}

// Row counts the int32 indices hold, and whole 64-bit words per row.
bool Valid(int64_t n, int64_t m, int64_t bytes) {
  return bytes > 0 && bytes % 8 == 0 && n >= 0 && m >= 0 &&
         n <= std::numeric_limits<int32_t>::max() && m <= std::numeric_limits<int32_t>::max();
}

}  // namespace

extern "C" {

int ks_match_abi() { return 1; }

// 1 when this CPU has the popcnt instruction the scan is compiled for.
int ks_match_supported() {
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
  __builtin_cpu_init();
  return __builtin_cpu_supports("popcnt") ? 1 : 0;
#else
  return 1;
#endif
}

// query: n x bytes, train: m x bytes (row-major, bytes % 8 == 0, 8-byte aligned rows are not
// required). Writes up to n matches (query index, train index, distance) and returns their
// count; -1 when out of memory, -2 for a row length that is not a multiple of 8 (or more rows
// than int32 indices hold).
int64_t ks_match_hamming(const uint8_t* query_bytes, int64_t n, const uint8_t* train_bytes,
                         int64_t m, int64_t bytes, double ratio, int32_t mutual,
                         int64_t* out_query, int64_t* out_train, double* out_distance) {
  if (!Valid(n, m, bytes)) return -2;
  if (n < 1 || m < 2) return 0;
  try {
    std::vector<int32_t> best, second, best_index, column_best, column_index;
    ScanAll<true>(query_bytes, n, train_bytes, m, bytes, &best, &second, &best_index,
                  &column_best, &column_index);
    int64_t count = 0;
    for (int64_t i = 0; i < n; ++i) {
      if (!(static_cast<double>(best[i]) < ratio * static_cast<double>(second[i]))) continue;
      const int32_t j = best_index[i];
      if (mutual && column_index[j] != i) continue;
      out_query[count] = i;
      out_train[count] = j;
      out_distance[count] = static_cast<double>(best[i]);
      ++count;
    }
    return count;
  } catch (const std::bad_alloc&) {
    return -1;
  }
}

// Each of the n query rows' nearest train row into out_index (n); 0, -1 when out of memory, -2
// for a row length that is not a multiple of 8 (or too many rows), -3 for no train row.
int ks_match_nearest(const uint8_t* query_bytes, int64_t n, const uint8_t* train_bytes,
                     int64_t m, int64_t bytes, int64_t* out_index) {
  if (!Valid(n, m, bytes)) return -2;
  if (m < 1) return -3;
  try {
    std::vector<int32_t> best, second, best_index;
    ScanAll<false>(query_bytes, n, train_bytes, m, bytes, &best, &second, &best_index, nullptr,
                   nullptr);
    for (int64_t i = 0; i < n; ++i) out_index[i] = best_index[i];
    return 0;
  } catch (const std::bad_alloc&) {
    return -1;
  }
}

}  // extern "C"
