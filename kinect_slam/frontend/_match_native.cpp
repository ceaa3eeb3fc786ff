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
//
// For 32-byte rows on a CPU with AVX-512's vector popcount (VPOPCNTDQ: Intel since Ice Lake,
// AMD since Zen 4) the scan takes eight train rows at once (ScanAll8): the train rows are laid
// out word by word in blocks of eight, each lane keeps its own nearest, second and index (and
// each train row its nearest query), and the lanes are merged by the same rules, so it finds
// what the scalar scan finds, to the index among equal distances. ks_match_vector chooses
// between the two (the tests compare them).
#include <cstdint>
#include <cstring>
#include <limits>
#include <new>
#include <vector>

#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#define KS_VECTOR 1
#define KS_AVX512 __attribute__((target("avx512f,avx512vl,avx512vpopcntdq")))
#else
#define KS_VECTOR 0
#endif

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

#if KS_VECTOR
bool g_vector = false;  // ks_match_vector: the eight-row scan, where the CPU has it

// The n x m scan of 32-byte rows, eight train rows at a time (see the top of this file); the
// same outputs as ScanAll.
template <bool kColumns>
KS_AVX512 void ScanAll8(const uint8_t* query_bytes, int64_t n, const uint8_t* train_bytes,
                        int64_t m, std::vector<int32_t>* best, std::vector<int32_t>* second,
                        std::vector<int32_t>* best_index, std::vector<int32_t>* column_best,
                        std::vector<int32_t>* column_index) {
  const int64_t blocks = (m + 7) / 8;
  // block b, word k, lane l: word k of train row 8b + l (rows past m are zero and masked)
  std::vector<uint64_t> train(blocks * 32, 0);
  for (int64_t j = 0; j < m; ++j) {
    uint64_t row[4];
    std::memcpy(row, train_bytes + j * 32, 32);
    for (int k = 0; k < 4; ++k) train[(j / 8) * 32 + k * 8 + j % 8] = row[k];
  }
  const int32_t kFar = std::numeric_limits<int32_t>::max();
  best->assign(n, 0);
  second->assign(n, 0);
  best_index->assign(n, -1);
  // per train row: its nearest query's distance and index (padded to whole blocks)
  std::vector<int64_t> columns_best(kColumns ? blocks * 8 : 0, kFar);
  std::vector<int64_t> columns_index(kColumns ? blocks * 8 : 0, -1);
  const __m512i lanes = _mm512_set_epi64(7, 6, 5, 4, 3, 2, 1, 0);
  const __m512i far = _mm512_set1_epi64(kFar);
  for (int64_t i = 0; i < n; ++i) {
    uint64_t q[4];
    std::memcpy(q, query_bytes + i * 32, 32);
    const __m512i q0 = _mm512_set1_epi64(static_cast<long long>(q[0]));
    const __m512i q1 = _mm512_set1_epi64(static_cast<long long>(q[1]));
    const __m512i q2 = _mm512_set1_epi64(static_cast<long long>(q[2]));
    const __m512i q3 = _mm512_set1_epi64(static_cast<long long>(q[3]));
    const __m512i row = _mm512_set1_epi64(i);
    __m512i d1 = far, d2 = far, j1 = _mm512_set1_epi64(-1);
    for (int64_t b = 0; b < blocks; ++b) {
      const uint64_t* t = train.data() + b * 32;
      __m512i d = _mm512_popcnt_epi64(_mm512_xor_si512(q0, _mm512_loadu_si512(t)));
      d = _mm512_add_epi64(d, _mm512_popcnt_epi64(_mm512_xor_si512(q1, _mm512_loadu_si512(t + 8))));
      d = _mm512_add_epi64(d,
                           _mm512_popcnt_epi64(_mm512_xor_si512(q2, _mm512_loadu_si512(t + 16))));
      d = _mm512_add_epi64(d,
                           _mm512_popcnt_epi64(_mm512_xor_si512(q3, _mm512_loadu_si512(t + 24))));
      const int64_t valid = m - b * 8;
      if (valid < 8) {
        d = _mm512_mask_blend_epi64(static_cast<__mmask8>((1u << valid) - 1), far, d);
      }
      // a lane's rows come in increasing order: a strictly nearer one takes the index
      const __mmask8 nearer = _mm512_cmplt_epi64_mask(d, d1);
      d2 = _mm512_min_epi64(d2, _mm512_max_epi64(d, d1));
      d1 = _mm512_min_epi64(d, d1);
      j1 = _mm512_mask_blend_epi64(nearer, j1,
                                   _mm512_add_epi64(lanes, _mm512_set1_epi64(b * 8)));
      if (kColumns) {
        int64_t* cb = columns_best.data() + b * 8;
        int64_t* ci = columns_index.data() + b * 8;
        const __m512i column = _mm512_loadu_si512(cb);
        const __mmask8 taken = _mm512_cmplt_epi64_mask(d, column);
        _mm512_storeu_si512(cb, _mm512_mask_blend_epi64(taken, column, d));
        _mm512_mask_storeu_epi64(ci, taken, row);
      }
    }
    // merge the lanes: the nearest is the lowest index among the lanes' equal nearest ones,
    // the second the smaller of that lane's second and every other lane's nearest
    int64_t lane_d1[8], lane_d2[8], lane_j1[8];
    _mm512_storeu_si512(lane_d1, d1);
    _mm512_storeu_si512(lane_d2, d2);
    _mm512_storeu_si512(lane_j1, j1);
    int chosen = -1;
    for (int l = 0; l < 8; ++l) {
      if (lane_j1[l] < 0) continue;
      if (chosen < 0 || lane_d1[l] < lane_d1[chosen] ||
          (lane_d1[l] == lane_d1[chosen] && lane_j1[l] < lane_j1[chosen])) chosen = l;
    }
    int64_t nearest = kFar, runner_up = kFar, index = -1;
    if (chosen >= 0) {
      nearest = lane_d1[chosen];
      index = lane_j1[chosen];
      runner_up = lane_d2[chosen];
      for (int l = 0; l < 8; ++l) {
        if (l != chosen && lane_d1[l] < runner_up) runner_up = lane_d1[l];
      }
    }
    (*best)[i] = static_cast<int32_t>(nearest);
    (*second)[i] = static_cast<int32_t>(runner_up);
    (*best_index)[i] = static_cast<int32_t>(index);
  }
  if (kColumns) {
    column_best->assign(columns_best.begin(), columns_best.begin() + m);
    column_index->assign(columns_index.begin(), columns_index.begin() + m);
  }
}

bool VectorSupported() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
         __builtin_cpu_supports("avx512vpopcntdq");
}
#endif

// ScanAll8 where it applies and is chosen, else ScanAll.
template <bool kColumns>
void Scan(const uint8_t* query_bytes, int64_t n, const uint8_t* train_bytes, int64_t m,
          int64_t bytes, std::vector<int32_t>* best, std::vector<int32_t>* second,
          std::vector<int32_t>* best_index, std::vector<int32_t>* column_best,
          std::vector<int32_t>* column_index) {
#if KS_VECTOR
  if (g_vector && bytes == 32) {
    ScanAll8<kColumns>(query_bytes, n, train_bytes, m, best, second, best_index, column_best,
                       column_index);
    return;
  }
#endif
  ScanAll<kColumns>(query_bytes, n, train_bytes, m, bytes, best, second, best_index,
                    column_best, column_index);
}

// Row counts the int32 indices hold, and whole 64-bit words per row.
bool Valid(int64_t n, int64_t m, int64_t bytes) {
  return bytes > 0 && bytes % 8 == 0 && n >= 0 && m >= 0 &&
         n <= std::numeric_limits<int32_t>::max() && m <= std::numeric_limits<int32_t>::max();
}

}  // namespace

extern "C" {

int ks_match_abi() { return 2; }

// enable: 1 to scan eight 32-byte rows at a time where this CPU can (AVX-512 VPOPCNTDQ), 0 for
// the scalar scan; returns 1 when the eight-row scan is now in use. Set once, before matching
// starts (the helper's load does, then the tests).
int ks_match_vector(int enable) {
#if KS_VECTOR
  g_vector = enable && VectorSupported();
  return g_vector ? 1 : 0;
#else
  (void)enable;
  return 0;
#endif
}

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
    Scan<true>(query_bytes, n, train_bytes, m, bytes, &best, &second, &best_index,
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
    Scan<false>(query_bytes, n, train_bytes, m, bytes, &best, &second, &best_index, nullptr,
                nullptr);
    for (int64_t i = 0; i < n; ++i) out_index[i] = best_index[i];
    return 0;
  } catch (const std::bad_alloc&) {
    return -1;
  }
}

}  // extern "C"
