// Native map-cloud helper for kinect_slam/mapping/dense.py: a plain shared library that
// cloud_native.py loads with ctypes (it is not a Python module). Two entry points:
// ks_camera_cloud, one keyframe's coloured voxel cloud in its camera frame (dense.camera_cloud),
// and ks_voxel_mean, the voxel means of a given cloud (dense.voxel_down_sample).
//
// Both compute what the numpy functions compute, to the bit (test_dense compares them on real
// and synthetic images):
//   * points: every `stride`-th depth pixel with 0 < z < max_depth (finite), row-major, at
//     x = (u - cx) * z / fx, y = (v - cy) * z / fy in double; colour rgb[pixel] / 255, where
//     the pixel is the depth pixel's own (clipped to the colour image) or, for a colour image
//     with lens distortion, the one the caller's index map gives;
//   * voxels: origin = each axis's minimum - voxel / 2, index = floor((p - origin) / voxel);
//     voxels in the order of their index triples (numpy's sorted unique keys
//     (i0 * n1 + i1) * n2 + i2, or rows), each the mean of its points summed in their input
//     order (numpy's bincount).
// A camera's cloud grows its sums in a hash table of index triples as the points come (only
// the voxels, far fewer than the points, are sorted); a given cloud's points are radix-sorted
// by their key, and each column summed in point order (see VoxelMeans). A cloud with a point
// that is not finite, or an index beyond 2^62, is left to numpy (-2).
// Built with -ffp-contract=off: no fused multiply-adds, numpy's rounding. One thread (ctypes
// releases the GIL).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <new>
#include <vector>

namespace {

const double kMaxIndex = 4611686018427387904.0;  // 2^62: larger voxel indices go to numpy

// Voxel sums of points in input order, in a hash table keyed by the voxel's index triple.
class Voxels {
 public:
  explicit Voxels(int64_t expected) {
    int64_t slots = 1024;
    while (slots < 2 * expected && slots < (int64_t(1) << 30)) slots *= 2;
    table_.assign(slots, -1);
    cells_.reserve(3 * expected);
    sums_.reserve(6 * expected);
    count_.reserve(expected);
  }

  // Adds a point (and its colour) to its voxel; the voxel's sums grow in the order of calls.
  void Add(const int64_t cell[3], const double point[3], const double colour[3]) {
    int32_t id = last_;
    const int64_t* c = id >= 0 ? &cells_[3 * static_cast<int64_t>(id)] : nullptr;
    if (c == nullptr || c[0] != cell[0] || c[1] != cell[1] || c[2] != cell[2]) {
      id = Find(cell);  // not the voxel of the point before (neighbouring pixels often are)
      last_ = id;
    }
    double* sum = &sums_[6 * static_cast<int64_t>(id)];
    for (int k = 0; k < 3; ++k) sum[k] += point[k];
    if (colour != nullptr) {
      for (int k = 0; k < 3; ++k) sum[3 + k] += colour[k];
    }
    ++count_[id];
  }

  // The voxel ids in the order of their index triples (numpy's sorted unique keys): one key
  // (i0 * n1 + i1) * n2 + i2 a voxel where the triples' span allows, else the triples.
  std::vector<int32_t> Order() const {
    const int64_t m = static_cast<int64_t>(count_.size());
    std::vector<int32_t> order(m);
    int64_t size[3] = {1, 1, 1};
    for (int64_t i = 0; i < m; ++i) {
      order[i] = static_cast<int32_t>(i);
      for (int k = 0; k < 3; ++k) size[k] = std::max(size[k], cells_[3 * i + k] + 1);
    }
    const int64_t* cells = cells_.data();
    if (static_cast<double>(size[0]) * static_cast<double>(size[1]) *
            static_cast<double>(size[2]) < kMaxIndex) {
      std::vector<std::pair<int64_t, int32_t>> keyed(m);
      for (int64_t i = 0; i < m; ++i) {
        const int64_t* c = cells + 3 * i;
        keyed[i] = {(c[0] * size[1] + c[1]) * size[2] + c[2], static_cast<int32_t>(i)};
      }
      std::sort(keyed.begin(), keyed.end());
      for (int64_t i = 0; i < m; ++i) order[i] = keyed[i].second;
      return order;
    }
    std::sort(order.begin(), order.end(), [cells](int32_t a, int32_t b) {
      const int64_t* x = cells + 3 * static_cast<int64_t>(a);
      const int64_t* y = cells + 3 * static_cast<int64_t>(b);
      if (x[0] != y[0]) return x[0] < y[0];
      if (x[1] != y[1]) return x[1] < y[1];
      return x[2] < y[2];
    });
    return order;
  }

  // Mean k (0-2 point, 3-5 colour) of voxel id, as numpy divides the sums by the counts.
  double Mean(int32_t id, int k) const {
    return sums_[6 * static_cast<int64_t>(id) + k] / static_cast<double>(count_[id]);
  }

 private:
  static uint64_t Hash(const int64_t cell[3]) {
    const uint64_t h = static_cast<uint64_t>(cell[0]) * 0x9E3779B97F4A7C15ull ^
                       static_cast<uint64_t>(cell[1]) * 0xC2B2AE3D27D4EB4Full ^
                       static_cast<uint64_t>(cell[2]) * 0x165667B19E3779F9ull;
    return h ^ (h >> 29);
  }

  // The id of the voxel `cell`, a new one (sums zero) when it has none yet.
  int32_t Find(const int64_t cell[3]) {
    uint64_t mask = table_.size() - 1;
    uint64_t slot = Hash(cell) & mask;
    while (true) {
      int32_t id = table_[slot];
      if (id < 0) {
        id = static_cast<int32_t>(count_.size());
        table_[slot] = id;
        cells_.insert(cells_.end(), cell, cell + 3);
        sums_.insert(sums_.end(), 6, 0.0);
        count_.push_back(0);
        if (2 * count_.size() > table_.size()) Grow();
        return id;
      }
      const int64_t* c = &cells_[3 * static_cast<int64_t>(id)];
      if (c[0] == cell[0] && c[1] == cell[1] && c[2] == cell[2]) return id;
      slot = (slot + 1) & mask;
    }
  }

  void Grow() {
    std::vector<int32_t> table(2 * table_.size(), -1);
    const uint64_t mask = table.size() - 1;
    for (size_t id = 0; id < count_.size(); ++id) {
      uint64_t slot = Hash(&cells_[3 * id]) & mask;
      while (table[slot] >= 0) slot = (slot + 1) & mask;
      table[slot] = static_cast<int32_t>(id);
    }
    table_.swap(table);
  }

  std::vector<int32_t> table_;
  std::vector<int64_t> cells_;
  std::vector<double> sums_;
  std::vector<int64_t> count_;
  int32_t last_ = -1;  // the voxel of the last point added
};

// The voxel grid's origin (each axis's minimum - voxel / 2) of n points, false when a point is
// not finite (numpy's answer is then not a voxel grid: left to it).
bool Origin(const double* points, int64_t n, double voxel, double origin[3], double high[3]) {
  double low[3] = {points[0], points[1], points[2]};
  for (int k = 0; k < 3; ++k) high[k] = points[k];
  for (int64_t i = 0; i < n; ++i) {
    for (int k = 0; k < 3; ++k) {
      const double value = points[3 * i + k];
      if (!std::isfinite(value)) return false;
      low[k] = std::min(low[k], value);
      high[k] = std::max(high[k], value);
    }
  }
  for (int k = 0; k < 3; ++k) origin[k] = low[k] - voxel * 0.5;
  return true;
}

// The voxel index of a point: floor((p - origin) / voxel), a truncation since the quotient is
// not negative; false beyond kMaxIndex.
bool Cell(const double* point, const double origin[3], double voxel, int64_t cell[3]) {
  for (int k = 0; k < 3; ++k) {
    const double q = (point[k] - origin[k]) / voxel;
    if (!(q < kMaxIndex)) return false;
    cell[k] = static_cast<int64_t>(q);
  }
  return true;
}

// The voxel means of the n points grouped by `order` (pairs of key and point, sorted by key:
// one voxel a run of equal keys) into out (then cast to T); the voxel count. As numpy's
// bincount: each point's voxel number first, then one column at a time summed in the points'
// own order into an array of one double a voxel (small enough for the cache: reading the
// points in voxel order instead missed it at every point, 50 against 15 ms for 360k points).
template <typename T, typename ColourOf>
int64_t SortedMeans(const double* points, const std::vector<std::pair<uint64_t, uint32_t>>& order,
                    bool with_colours, ColourOf colour_of, T* out_points, T* out_colours) {
  const int64_t n = static_cast<int64_t>(order.size());
  std::vector<uint32_t> voxel_of(n);
  int64_t voxels = 0;
  for (int64_t j = 0; j < n; ++j) {
    if (j > 0 && order[j].first != order[j - 1].first) ++voxels;
    voxel_of[order[j].second] = static_cast<uint32_t>(voxels);
  }
  ++voxels;
  std::vector<double> count(voxels, 0.0), sum(voxels);
  for (int64_t i = 0; i < n; ++i) count[voxel_of[i]] += 1.0;
  for (int column = 0; column < (with_colours ? 6 : 3); ++column) {
    std::fill(sum.begin(), sum.end(), 0.0);
    if (column < 3) {
      for (int64_t i = 0; i < n; ++i) sum[voxel_of[i]] += points[3 * i + column];
    } else {
      for (int64_t i = 0; i < n; ++i) {
        double colour[3];
        colour_of(i, colour);
        sum[voxel_of[i]] += colour[column - 3];
      }
    }
    T* out = column < 3 ? out_points + column : out_colours + column - 3;
    for (int64_t v = 0; v < voxels; ++v) out[3 * v] = static_cast<T>(sum[v] / count[v]);
  }
  return voxels;
}

// (key, point) pairs sorted by key, stably (a least-significant-digit radix sort, 11 bits a
// pass, over the `bits` low bits of the keys).
void RadixSort(std::vector<std::pair<uint64_t, uint32_t>>* pairs, int bits) {
  const int kDigit = 11;
  std::vector<std::pair<uint64_t, uint32_t>> scratch(pairs->size());
  std::vector<int64_t> start(size_t(1) << kDigit);
  for (int shift = 0; shift < bits; shift += kDigit) {
    std::fill(start.begin(), start.end(), 0);
    const uint64_t mask = (uint64_t(1) << kDigit) - 1;
    for (const auto& pair : *pairs) ++start[(pair.first >> shift) & mask];
    int64_t total = 0;
    for (auto& bucket : start) {
      const int64_t count = bucket;
      bucket = total;
      total += count;
    }
    for (const auto& pair : *pairs) scratch[start[(pair.first >> shift) & mask]++] = pair;
    pairs->swap(scratch);
  }
}

// The voxel means of n points and, with_colours, of their colours (colour_of(i, out) writes
// point i's) into n-row outputs, in numpy's order and rounding (then cast to T); the voxel
// count, or -2 for a cloud numpy must compute (a point not finite, an index beyond 2^62).
// Voxels are found in a hash table, or with by_sorting by sorting one key per point (what numpy
// does) when the index span allows one. A camera's cloud (raster order: neighbouring pixels
// share a voxel, the table's last voxel is the next point's) takes 12 ms a teddy frame with the
// table, 17 sorted; the union of keyframe clouds (a point a voxel of each keyframe: every point
// a lookup that misses the cache) 80-110 ms with the table, 22-32 ms sorted (348k points of a
// teddy run's map).
template <typename T, typename ColourOf>
int64_t VoxelMeans(const double* points, int64_t n, double voxel, bool with_colours,
                   ColourOf colour_of, T* out_points, T* out_colours, bool by_sorting) {
  if (n == 0) return 0;
  double origin[3], high[3];
  if (!Origin(points, n, voxel, origin, high)) return -2;
  // the largest index of each axis is the highest point's (the index grows with the value)
  int64_t size[3];
  if (!Cell(high, origin, voxel, size)) return -2;
  for (int k = 0; k < 3; ++k) size[k] += 1;
  if (by_sorting && n < (int64_t(1) << 32) &&
      static_cast<double>(size[0]) * static_cast<double>(size[1]) *
              static_cast<double>(size[2]) < kMaxIndex) {
    std::vector<std::pair<uint64_t, uint32_t>> order(n);
    for (int64_t i = 0; i < n; ++i) {
      int64_t c[3];
      Cell(points + 3 * i, origin, voxel, c);  // below `high`'s: within the span
      order[i] = {static_cast<uint64_t>((c[0] * size[1] + c[1]) * size[2] + c[2]),
                  static_cast<uint32_t>(i)};
    }
    const uint64_t largest = static_cast<uint64_t>(size[0] * size[1] * size[2] - 1);
    int bits = 0;
    while (bits < 64 && (largest >> bits) != 0) ++bits;
    RadixSort(&order, bits);
    return SortedMeans(points, order, with_colours, colour_of, out_points, out_colours);
  }
  Voxels voxels(n / 4);
  for (int64_t i = 0; i < n; ++i) {
    int64_t cell[3];
    if (!Cell(points + 3 * i, origin, voxel, cell)) return -2;
    double colour[3];
    if (with_colours) colour_of(i, colour);
    voxels.Add(cell, points + 3 * i, with_colours ? colour : nullptr);
  }
  const std::vector<int32_t> order = voxels.Order();
  for (size_t j = 0; j < order.size(); ++j) {
    for (int k = 0; k < 3; ++k) {
      out_points[3 * j + k] = static_cast<T>(voxels.Mean(order[j], k));
      if (with_colours) out_colours[3 * j + k] = static_cast<T>(voxels.Mean(order[j], 3 + k));
    }
  }
  return static_cast<int64_t>(order.size());
}

}  // namespace

extern "C" {

int ks_cloud_abi() { return 1; }

struct CameraCloudRequest {
  const float* depth;  // height x width, metres
  int64_t height, width, stride;
  double fx, fy, cx, cy, max_depth;
  const uint8_t* rgb;  // rgb_height x rgb_width x 3
  int64_t rgb_height, rgb_width;
  const int64_t* colour_index;  // height x width: the rgb pixel (row * rgb_width + column) of
                                // each depth pixel, or null for the depth pixel's own
  double voxel;                 // <= 0: every point
  float* points;                // out: capacity x 3
  float* colours;               // out: capacity x 3
  int64_t capacity;             // at least ceil(height / stride) * ceil(width / stride)
  int64_t count;                // out
};

// 0, or -1 out of memory, -2 a cloud for numpy, -3 a capacity too small.
int ks_camera_cloud(CameraCloudRequest* request) {
  CameraCloudRequest& r = *request;
  const int64_t rows = (r.height + r.stride - 1) / r.stride;
  const int64_t columns = (r.width + r.stride - 1) / r.stride;
  if (r.capacity < rows * columns) return -3;
  try {
    std::vector<double> points;  // n x 3
    std::vector<int64_t> pixels;  // n: the colour pixel of each point
    points.reserve(3 * rows * columns);
    pixels.reserve(rows * columns);
    // numpy compares float32 depth with a Python float in float32
    const float max_depth = static_cast<float>(r.max_depth);
    for (int64_t v = 0; v < r.height; v += r.stride) {
      const float* row = r.depth + v * r.width;
      for (int64_t u = 0; u < r.width; u += r.stride) {
        const float d = row[u];
        if (!(d > 0.0f) || !(d < max_depth) || !std::isfinite(d)) continue;
        const double z = d;
        points.push_back((static_cast<double>(u) - r.cx) * z / r.fx);
        points.push_back((static_cast<double>(v) - r.cy) * z / r.fy);
        points.push_back(z);
        pixels.push_back(r.colour_index != nullptr
                             ? r.colour_index[v * r.width + u]
                             : std::min(v, r.rgb_height - 1) * r.rgb_width +
                                   std::min(u, r.rgb_width - 1));
      }
    }
    const int64_t n = static_cast<int64_t>(pixels.size());
    if (r.voxel <= 0 || n == 0) {
      for (int64_t i = 0; i < n; ++i) {
        for (int k = 0; k < 3; ++k) {
          r.points[3 * i + k] = static_cast<float>(points[3 * i + k]);
          r.colours[3 * i + k] = static_cast<float>(r.rgb[3 * pixels[i] + k] / 255.0);
        }
      }
      r.count = n;
      return 0;
    }
    const uint8_t* rgb = r.rgb;
    const int64_t count = VoxelMeans(
        points.data(), n, r.voxel, true,
        [rgb, &pixels](int64_t i, double* colour) {
          const uint8_t* c = rgb + 3 * pixels[i];
          for (int k = 0; k < 3; ++k) colour[k] = c[k] / 255.0;
        },
        r.points, r.colours, false);
    if (count < 0) return static_cast<int>(count);
    r.count = count;
    return 0;
  } catch (const std::bad_alloc&) {
    return -1;
  }
}

// The voxel means of n points and (optionally, else null) colours, into n-row outputs; the
// voxel count, -1 out of memory, -2 a cloud for numpy (a point not finite, an index beyond
// 2^62).
int64_t ks_voxel_mean(const double* points, const double* colours, int64_t n, double voxel,
                      double* out_points, double* out_colours) {
  try {
    return VoxelMeans(
        points, n, voxel, colours != nullptr,
        [colours](int64_t i, double* colour) {
          for (int k = 0; k < 3; ++k) colour[k] = colours[3 * i + k];
        },
        out_points, out_colours, true);
  } catch (const std::bad_alloc&) {
    return -1;
  }
}

}  // extern "C"
