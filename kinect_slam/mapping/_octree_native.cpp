// Native helper for pyoctomap OcTrees: a plain shared library that kinect_slam/octree_native.py
// loads with ctypes (it is not a Python module). Two entry points: ks_octree_insert, the sorted
// insertion of one depth cloud (below), and ks_octree_leaves, the list of the tree's leaves.
//
// OctoMap's insertPointCloud gathers the voxels its rays cross in a hash set, then updates them
// one by one in the set's order, which is random: each update walks down from the root and back
// up, bringing every inner node on the path up to date. In a tree larger than the cache most of
// the time goes to cache misses and to those repeated inner-node updates. This makes the same
// change to the same tree with OctoMap's own functions, in the tree's order:
//   1. Rays: the voxels each ray crosses, by OctoMap's ray walk (computeRayKeys) with its
//      rounding; the endpoint voxel is occupied, a ray longer than max_range is cut there and
//      marks free space only, and a voxel hit by one ray is not also made free by another
//      (computeUpdate).
//   2. Sort: the voxels along the Morton curve, which is the tree's depth-first order.
//   3. Tree: one depth-first walk applies the updates and visits each node above them once,
//      after its children (see Apply).
// The result is the tree insertPointCloud makes, node for node and bit for bit
// (test/test_octree_native.py compares the serialised trees).
//
// What this relies on, checked by octree_native.py before first use: OctoMap's functions, found
// by their mangled names in pyoctomap's OcTree module (Itanium C++ ABI); an OcTreeKey is three
// uint16; a node starts with its children array, followed by its float log-odds
// (OcTreeDataNode<float>).
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <limits>
#include <new>
#include <stdexcept>
#include <vector>

namespace {

const int kTreeDepth = 16;
const int kTreeMaxVal = 32768;       // OcTree's key of coordinate 0
const uint64_t kMaxBitmapBits = uint64_t(1) << 28;  // 32 MiB; larger boxes go to OctoMap
const int kPad = 2;                  // voxels around the rays' key box (rounding at faces)
const double kMaxCoordinate = 1e6;   // m; points beyond are left to OctoMap (no float overflow)

struct Key {
  uint16_t k[3];
};

struct Node {
  Node** children;  // NULL for a leaf (or, after deleteNodeChild, all eight entries NULL)
  float log_odds;
};

typedef Node* (*UpdateNodeFn)(void* tree, const Key* key, float log_odds_update, bool lazy_eval);
typedef void (*UpdateLogOddsFn)(const void* tree, Node* node, const float* update);
typedef void (*ExpandNodeFn)(void* tree, Node* node);
typedef bool (*PruneNodeFn)(void* tree, Node* node);
typedef float (*MaxChildLogOddsFn)(const Node* node);

struct Vec {
  float x, y, z;
};

inline Vec operator-(const Vec& a, const Vec& b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }

// octomath::Vector3::norm: the squared norm in float, its square root in double.
inline double norm(const Vec& v) {
  const float squared = v.x * v.x + v.y * v.y + v.z * v.z;
  return std::sqrt(static_cast<double>(squared));
}

inline Vec divided(const Vec& v, float s) { return {v.x / s, v.y / s, v.z / s}; }

// Morton code of a key: bit b of x, y, z goes to bit 3b, 3b+1, 3b+2. At depth d the octree's
// child index is the key bits 15-d of (x, y, z) as (1, 2, 4), so sorted codes are in the tree's
// depth-first order.
inline uint64_t spread(uint64_t v) {
  v &= 0xffffULL;
  v = (v | (v << 16)) & 0x0000ff0000ffULL;
  v = (v | (v << 8)) & 0x00f00f00f00fULL;
  v = (v | (v << 4)) & 0x0c30c30c30c3ULL;
  v = (v | (v << 2)) & 0x249249249249ULL;
  return v;
}

inline uint16_t compact(uint64_t v) {
  v &= 0x249249249249ULL;
  v = (v | (v >> 2)) & 0x0c30c30c30c3ULL;
  v = (v | (v >> 4)) & 0x00f00f00f00fULL;
  v = (v | (v >> 8)) & 0x0000ff0000ffULL;
  v = (v | (v >> 16)) & 0xffffULL;
  return static_cast<uint16_t>(v);
}

inline uint64_t morton(const uint16_t k[3]) {
  return spread(k[0]) | (spread(k[1]) << 1) | (spread(k[2]) << 2);
}

inline Key key_of(uint64_t code) {
  return Key{{compact(code), compact(code >> 1), compact(code >> 2)}};
}

// Least-significant-digit radix sort of 48-bit codes, four passes of 12 bits.
void radix_sort(std::vector<uint64_t>& codes) {
  std::vector<uint64_t> scratch(codes.size());
  std::vector<size_t> count(4096);
  for (int pass = 0; pass < 4; ++pass) {
    const int shift = 12 * pass;
    std::fill(count.begin(), count.end(), 0);
    for (uint64_t c : codes) ++count[(c >> shift) & 4095];
    size_t total = 0;
    for (size_t& n : count) {
      const size_t here = n;
      n = total;
      total += here;
    }
    for (uint64_t c : codes) scratch[count[(c >> shift) & 4095]++] = c;
    codes.swap(scratch);
  }
}

// OctoMap's key arithmetic (OcTreeBaseImpl::coordToKeyChecked, keyToCoord).
struct Grid {
  double resolution;
  double factor;  // 1 / resolution

  bool key(float coordinate, uint16_t& out) const {
    const double scaled = std::floor(factor * static_cast<double>(coordinate));
    if (!(scaled >= -kTreeMaxVal && scaled < kTreeMaxVal)) return false;  // before any cast
    out = static_cast<uint16_t>(static_cast<int>(scaled) + kTreeMaxVal);
    return true;
  }
  bool key(const Vec& p, uint16_t out[3]) const {
    return key(p.x, out[0]) && key(p.y, out[1]) && key(p.z, out[2]);
  }
  double center(uint16_t k) const {
    return (static_cast<double>(static_cast<int>(k) - kTreeMaxVal) + 0.5) * resolution;
  }
};

// The set of voxels crossed by the rays: one bit per voxel of the rays' key box, and the Morton
// codes of the voxels in the order first seen.
class VoxelSet {
 public:
  VoxelSet(const int low[3], const int high[3]) {
    for (int i = 0; i < 3; ++i) {
      low_[i] = std::max(low[i] - kPad, 0);
      high_[i] = std::min(high[i] + kPad, 2 * kTreeMaxVal - 1);
      size_[i] = static_cast<uint64_t>(high_[i] - low_[i] + 1);
    }
    stride_[2] = 1;
    stride_[1] = size_[2];
    stride_[0] = size_[1] * size_[2];
    bits_.assign((size_[0] * stride_[0] + 63) / 64, 0);
  }
  static uint64_t volume(const int low[3], const int high[3]) {
    uint64_t v = 1;
    for (int i = 0; i < 3; ++i) v *= static_cast<uint64_t>(high[i] - low[i] + 1 + 2 * kPad);
    return v;
  }
  // Inside the box (which lies within the valid keys).
  bool inside(int x, int y, int z) const {
    return x >= low_[0] && x <= high_[0] && y >= low_[1] && y <= high_[1] && z >= low_[2] &&
           z <= high_[2];
  }
  uint64_t index(int x, int y, int z) const {
    return (x - low_[0]) * stride_[0] + (y - low_[1]) * stride_[1] + (z - low_[2]);
  }
  uint64_t stride(int axis) const { return stride_[axis]; }
  void add(uint64_t index, int x, int y, int z) {
    uint64_t& word = bits_[index >> 6];
    const uint64_t bit = uint64_t(1) << (index & 63);
    if (word & bit) return;
    word |= bit;
    const uint16_t k[3] = {static_cast<uint16_t>(x), static_cast<uint16_t>(y),
                           static_cast<uint16_t>(z)};
    codes_.push_back(morton(k));
  }
  std::vector<uint64_t>& codes() { return codes_; }

 private:
  int low_[3], high_[3];
  uint64_t size_[3], stride_[3];
  std::vector<uint64_t> bits_;
  std::vector<uint64_t> codes_;
};

// OcTreeBaseImpl::computeRayKeys from `origin` (voxel `from`) to `end` (voxel `to`), into `set`:
// the origin's voxel and every voxel up to the end's, the end's excluded. False when the walk
// leaves the set's box (only through rounding, or at the edge of the key range; the caller then
// lets OctoMap do the cloud). The walk keeps its state in scalars, not arrays indexed by the
// axis, so that it stays in registers; the order of comparisons is OctoMap's.
bool walk_ray(const Grid& grid, const Vec& origin, const Vec& end, const uint16_t from[3],
              const uint16_t to[3], VoxelSet& set) {
  if (from[0] == to[0] && from[1] == to[1] && from[2] == to[2]) return true;
  int x = from[0], y = from[1], z = from[2];
  uint64_t index = set.index(x, y, z);
  set.add(index, x, y, z);
  const Vec offset = end - origin;
  const float length = static_cast<float>(norm(offset));
  const Vec direction = divided(offset, length);
  const float dir[3] = {direction.x, direction.y, direction.z};
  const float start[3] = {origin.x, origin.y, origin.z};
  int step[3];
  double t_max[3], t_delta[3];
  int64_t index_step[3];
  for (int i = 0; i < 3; ++i) {
    step[i] = dir[i] > 0.0f ? 1 : (dir[i] < 0.0f ? -1 : 0);
    index_step[i] = step[i] * static_cast<int64_t>(set.stride(i));
    if (step[i] != 0) {
      double border = grid.center(from[i]);
      border += static_cast<float>(step[i] * grid.resolution * 0.5);
      t_max[i] = (border - start[i]) / dir[i];
      t_delta[i] = grid.resolution / std::fabs(dir[i]);
    } else {
      t_max[i] = std::numeric_limits<double>::max();
      t_delta[i] = std::numeric_limits<double>::max();
    }
  }
  double tx = t_max[0], ty = t_max[1], tz = t_max[2];
  const int to_x = to[0], to_y = to[1], to_z = to[2];
  while (true) {
    if (tx < ty && tx < tz) {
      x += step[0];
      tx += t_delta[0];
      index += index_step[0];
    } else if (!(tx < ty) && ty < tz) {
      y += step[1];
      ty += t_delta[1];
      index += index_step[1];
    } else {
      z += step[2];
      tz += t_delta[2];
      index += index_step[2];
    }
    if (x == to_x && y == to_y && z == to_z) return true;
    if (std::min(std::min(tx, ty), tz) > length) return true;
    if (!set.inside(x, y, z)) return false;
    set.add(index, x, y, z);
  }
}

inline unsigned child_index(uint64_t code, int depth) {
  return static_cast<unsigned>(code >> (3 * (kTreeDepth - 1 - depth))) & 7;
}

const uint64_t kCode = (uint64_t(1) << 48) - 1;
const uint64_t kHit = uint64_t(1) << 48;   // flag on the code of an occupied voxel
const uint64_t kDone = uint64_t(1) << 49;  // flag: updated already, by updateNode

// Step 3, one depth-first walk over the sorted codes. OctoMap's insertPointCloud calls
// updateNode (without lazy_eval) for each of them in turn:
// - updateNode looks the key up (search: the depth-16 node, a pruned leaf above it, or nothing
//   when an inner node lacks the child) and returns at once when that leaf is clamped towards
//   the update;
// - else it walks down from the root, expanding a pruned leaf on the way (expandNode: eight
//   children with its value) and creating missing children, and updates the depth-16 node
//   (updateNodeLogOdds);
// - then, back up the path, each node is pruned if its children agree (pruneNode), else takes
//   the largest log-odds of its children.
// Here a pruned leaf is expanded and a voxel updated by the same OctoMap functions; a missing
// child is made by OctoMap's updateNode (lazy_eval: no inner nodes brought up to date) for the
// first key below it, the others follow in the walk; and each node above a change is pruned or
// updated once, after its children. Updates of different voxels commute, so the tree ends as
// after the sequence.
struct Apply {
  void* tree;
  UpdateNodeFn update_node;
  UpdateLogOddsFn update_log_odds;
  ExpandNodeFn expand_node;
  PruneNodeFn prune_node;
  MaxChildLogOddsFn max_child_log_odds;
  float hit, miss, clamp_min, clamp_max;
  uint64_t* codes;
  int64_t updated = 0;

  float update_of(uint64_t code) const { return (code & kHit) ? hit : miss; }
  bool clamped(float log_odds, float update) const {
    return (update >= 0 && log_odds >= clamp_max) || (update <= 0 && log_odds <= clamp_min);
  }

  // OcTreeBaseImpl::nodeHasChildren: a children array whose entries were all deleted is none.
  static bool is_leaf(const Node* node) {
    if (node->children == nullptr) return true;
    for (int i = 0; i < 8; ++i)
      if (node->children[i] != nullptr) return false;
    return true;
  }

  // Updates codes[lo, hi), all below `node` at `depth`; true when the subtree changed.
  bool visit(Node* node, int depth, size_t lo, size_t hi) {
    if (is_leaf(node)) {  // a voxel, or a pruned leaf standing for several
      if (codes[lo] & kDone) return true;
      size_t i = lo;
      while (i < hi && clamped(node->log_odds, update_of(codes[i]))) ++i;
      if (i == hi) return false;  // every lookup ends here, clamped: no change
      if (depth == kTreeDepth) {
        const float update = update_of(codes[lo]);
        update_log_odds(tree, node, &update);
        ++updated;
        return true;
      }
      expand_node(tree, node);
    }
    bool changed = false;
    for (size_t i = lo; i < hi;) {
      const unsigned index = child_index(codes[i], depth);
      size_t j = i + 1;
      while (j < hi && child_index(codes[j], depth) == index) ++j;
      if (node->children[index] == nullptr) {  // unknown space below: OctoMap creates it
        const Key key = key_of(codes[i] & kCode);
        update_node(tree, &key, update_of(codes[i]), true);
        codes[i] |= kDone;  // the walk below still brings its new inner nodes up to date
        ++updated;
        if (node->children[index] == nullptr) throw std::runtime_error("updateNode made no node");
      }
      changed |= visit(node->children[index], depth + 1, i, j);
      i = j;
    }
    if (changed && !prune_node(tree, node)) node->log_odds = max_child_log_odds(node);
    return changed;
  }
};

// The finite points into `kept`. With `prefilter`, OctreeMap._one_endpoint_per_voxel in C++
// (test/test_octree_native.py compares the two): points beyond max_range moved onto the sphere
// just outside it, then the first point in each voxel by OctoMap's rounding (float
// coordinates). False when the points' voxel box is too large for the bitmap.
bool select_points(const double* points, size_t count, const double origin[3], double max_range,
                   double resolution, bool prefilter, std::vector<double>& kept) {
  std::vector<double> moved;
  moved.reserve(3 * count);
  for (size_t n = 0; n < count; ++n) {
    const double* p = points + 3 * n;
    if (!std::isfinite(p[0]) || !std::isfinite(p[1]) || !std::isfinite(p[2])) continue;
    if (!(std::fabs(p[0]) < kMaxCoordinate && std::fabs(p[1]) < kMaxCoordinate &&
          std::fabs(p[2]) < kMaxCoordinate))
      return false;  // far outside the tree (its keys span +-1638 m at 5 cm): OctoMap's case
    double q[3] = {p[0], p[1], p[2]};
    if (prefilter && max_range > 0) {
      const double d[3] = {p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]};
      const double range = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
      if (range > max_range) {
        const double scale = (max_range + resolution) / range;
        for (int i = 0; i < 3; ++i) q[i] = origin[i] + d[i] * scale;
      }
    }
    moved.insert(moved.end(), q, q + 3);
  }
  if (!prefilter) {
    kept.swap(moved);
    return true;
  }
  const size_t finite = moved.size() / 3;
  std::vector<int64_t> keys(moved.size());
  int64_t low[3] = {0, 0, 0}, high[3] = {0, 0, 0};
  const double factor = 1.0 / resolution;
  for (size_t n = 0; n < finite; ++n) {
    for (int i = 0; i < 3; ++i) {
      const double c = static_cast<double>(static_cast<float>(moved[3 * n + i]));
      const int64_t k = static_cast<int64_t>(std::floor(c * factor));  // |c| bounded above
      keys[3 * n + i] = k;
      low[i] = n == 0 ? k : std::min(low[i], k);
      high[i] = n == 0 ? k : std::max(high[i], k);
    }
  }
  uint64_t size[3], volume = 1;
  for (int i = 0; i < 3; ++i) {
    size[i] = static_cast<uint64_t>(high[i] - low[i] + 1);
    if (size[i] > kMaxBitmapBits) return false;
    volume *= size[i];
    if (volume > kMaxBitmapBits) return false;
  }
  std::vector<uint64_t> bits((volume + 63) / 64, 0);
  kept.clear();
  for (size_t n = 0; n < finite; ++n) {
    const int64_t* k = &keys[3 * n];
    const uint64_t index = (static_cast<uint64_t>(k[0] - low[0]) * size[1] +
                            static_cast<uint64_t>(k[1] - low[1])) * size[2] +
                           static_cast<uint64_t>(k[2] - low[2]);
    uint64_t& word = bits[index >> 6];
    const uint64_t bit = uint64_t(1) << (index & 63);
    if (word & bit) continue;
    word |= bit;
    kept.insert(kept.end(), &moved[3 * n], &moved[3 * n] + 3);
  }
  return true;
}

double seconds_since(std::chrono::steady_clock::time_point& mark) {
  const auto now = std::chrono::steady_clock::now();
  const double s = std::chrono::duration<double>(now - mark).count();
  mark = now;
  return s;
}

}  // namespace

extern "C" {

// The OctoMap functions (members take the object as first argument, Itanium C++ ABI), all of
// OcTree's bases for octomap::OcTreeNode:
//   update_node           OccupancyOcTreeBase::updateNode(const OcTreeKey&, float, bool)
//   update_node_log_odds  OccupancyOcTreeBase::updateNodeLogOdds(OcTreeNode*, const float&) const
//   expand_node           OcTreeBaseImpl::expandNode(OcTreeNode*)
//   prune_node            OcTreeBaseImpl::pruneNode(OcTreeNode*)
//   max_child_log_odds    OcTreeNode::getMaxChildLogOdds() const
struct KsOctreeInsert {
  void* tree;  // octomap::OcTree*
  Node* root;  // its root, not NULL
  void* update_node;
  void* update_node_log_odds;
  void* expand_node;
  void* prune_node;
  void* max_child_log_odds;
  const double* points;  // count x 3, world frame; non-finite ones are dropped
  int64_t count;
  int32_t prefilter;  // one endpoint per voxel first (see select_points)
  double origin[3];
  double max_range;  // < 0: unlimited
  double resolution;
  float hit_log_odds, miss_log_odds, clamp_min_log_odds, clamp_max_log_odds;
};

struct KsOctreeInsertStats {
  int64_t rays;             // points after the prefilter
  int64_t free_voxels;      // crossed by a ray and not hit
  int64_t occupied_voxels;  // hit
  int64_t updated;          // voxels changed (the others were clamped already)
  double seconds[3];        // rays (prefilter included), sort, tree
};

// The version of the interface (KsOctreeInsert, KsOctreeInsertStats, ks_octree_leaves), checked
// by octree_native.py: a build older than its Python side is refused.
int ks_octree_abi() { return 3; }

// 0: inserted. 1: not done, let OctoMap insert it (the points or the rays' box too large, a ray
// walked out of the box, or a coordinate beyond 1e6 m). 2: out of memory before the tree was
// touched. 3: out of memory while updating. 4: another error before the tree was touched.
// 5: another error while updating. After 3 and 5 the inner nodes may be stale (call
// updateInnerOccupancy).
int ks_octree_insert(const KsOctreeInsert* in, KsOctreeInsertStats* stats) {
  bool touched = false;
  for (int i = 0; i < 3; ++i)
    if (!(std::fabs(in->origin[i]) < kMaxCoordinate)) return 1;
  try {
    auto mark = std::chrono::steady_clock::now();
    const Grid grid{in->resolution, 1.0 / in->resolution};
    const Vec origin{static_cast<float>(in->origin[0]), static_cast<float>(in->origin[1]),
                     static_cast<float>(in->origin[2])};
    uint16_t origin_key[3] = {0, 0, 0};
    const bool origin_ok = grid.key(origin, origin_key);
    std::vector<double> selected;
    if (!select_points(in->points, static_cast<size_t>(in->count), in->origin, in->max_range,
                       in->resolution, in->prefilter != 0, selected))
      return 1;
    const double* points = selected.data();
    const size_t count = selected.size() / 3;
    stats->rays = static_cast<int64_t>(count);

    // Each ray's end (cut at max_range) and whether its endpoint voxel is hit.
    std::vector<Vec> ends(count);
    std::vector<uint16_t> end_keys(3 * ends.size());
    std::vector<uint8_t> walk(ends.size());
    std::vector<uint64_t> hits;
    int low[3], high[3];
    for (int i = 0; i < 3; ++i) low[i] = high[i] = origin_key[i];
    for (size_t n = 0; n < ends.size(); ++n) {
      const double* q = points + 3 * n;
      const Vec p{static_cast<float>(q[0]), static_cast<float>(q[1]), static_cast<float>(q[2])};
      const Vec offset = p - origin;
      const double range = norm(offset);
      if (in->max_range < 0.0 || range <= in->max_range) {
        ends[n] = p;
        uint16_t k[3];
        if (grid.key(p, k)) hits.push_back(morton(k));
      } else {
        const Vec direction = range > 0 ? divided(offset, static_cast<float>(range)) : offset;
        const float cut = static_cast<float>(in->max_range);
        ends[n] = {origin.x + direction.x * cut, origin.y + direction.y * cut,
                   origin.z + direction.z * cut};
      }
      uint16_t* k = &end_keys[3 * n];
      walk[n] = origin_ok && grid.key(ends[n], k);
      if (walk[n]) {
        for (int i = 0; i < 3; ++i) {
          low[i] = std::min(low[i], static_cast<int>(k[i]));
          high[i] = std::max(high[i], static_cast<int>(k[i]));
        }
      }
    }
    if (VoxelSet::volume(low, high) > kMaxBitmapBits) return 1;
    VoxelSet crossed(low, high);
    for (size_t n = 0; n < ends.size(); ++n) {
      if (walk[n] && !walk_ray(grid, origin, ends[n], origin_key, &end_keys[3 * n], crossed))
        return 1;
    }
    stats->seconds[0] = seconds_since(mark);

    std::sort(hits.begin(), hits.end());
    hits.erase(std::unique(hits.begin(), hits.end()), hits.end());
    std::vector<uint64_t>& crossed_codes = crossed.codes();
    radix_sort(crossed_codes);
    std::vector<uint64_t> free_codes;
    free_codes.reserve(crossed_codes.size());
    std::set_difference(crossed_codes.begin(), crossed_codes.end(), hits.begin(), hits.end(),
                        std::back_inserter(free_codes));
    stats->free_voxels = static_cast<int64_t>(free_codes.size());
    stats->occupied_voxels = static_cast<int64_t>(hits.size());
    stats->seconds[1] = seconds_since(mark);

    std::vector<uint64_t> codes(free_codes.size() + hits.size());
    for (uint64_t& code : hits) code |= kHit;
    std::merge(free_codes.begin(), free_codes.end(), hits.begin(), hits.end(), codes.begin(),
               [](uint64_t a, uint64_t b) { return (a & kCode) < (b & kCode); });
    Apply apply{in->tree,
                reinterpret_cast<UpdateNodeFn>(in->update_node),
                reinterpret_cast<UpdateLogOddsFn>(in->update_node_log_odds),
                reinterpret_cast<ExpandNodeFn>(in->expand_node),
                reinterpret_cast<PruneNodeFn>(in->prune_node),
                reinterpret_cast<MaxChildLogOddsFn>(in->max_child_log_odds),
                in->hit_log_odds, in->miss_log_odds, in->clamp_min_log_odds,
                in->clamp_max_log_odds, codes.data()};
    touched = true;
    apply.visit(in->root, 0, 0, codes.size());
    stats->updated = apply.updated;
    stats->seconds[2] = seconds_since(mark);
    return 0;
  } catch (const std::bad_alloc&) {
    return touched ? 3 : 2;
  } catch (...) {
    return touched ? 5 : 4;
  }
}

// Every leaf of the tree below `root`, in depth-first order: the key of its lowest voxel, its
// depth (16: one voxel; less: a pruned leaf standing for 8^(16 - depth) voxels) and log-odds.
// Writes at most `capacity` leaves; returns how many there are (call again with more room when
// that is larger). A node whose children were all deleted is a leaf (nodeHasChildren).
int64_t ks_octree_leaves(const Node* root, int64_t capacity, uint16_t* keys, uint8_t* depths,
                         float* log_odds) {
  struct Walk {
    int64_t capacity, count = 0;
    uint16_t* keys;
    uint8_t* depths;
    float* log_odds;
    void visit(const Node* node, int depth, unsigned x, unsigned y, unsigned z) {
      bool leaf = true;
      if (node->children != nullptr && depth < kTreeDepth) {
        const unsigned bit = 1u << (kTreeDepth - 1 - depth);
        for (unsigned i = 0; i < 8; ++i) {
          const Node* child = node->children[i];
          if (child == nullptr) continue;
          leaf = false;
          visit(child, depth + 1, x | ((i & 1) ? bit : 0), y | ((i & 2) ? bit : 0),
                z | ((i & 4) ? bit : 0));
        }
      }
      if (!leaf) return;
      if (count < capacity) {
        keys[3 * count] = static_cast<uint16_t>(x);
        keys[3 * count + 1] = static_cast<uint16_t>(y);
        keys[3 * count + 2] = static_cast<uint16_t>(z);
        depths[count] = static_cast<uint8_t>(depth);
        log_odds[count] = node->log_odds;
      }
      ++count;
    }
  };
  if (root == nullptr) return 0;
  Walk walk{capacity, 0, keys, depths, log_odds};
  walk.visit(root, 0, 0, 0, 0);
  return walk.count;
}

}  // extern "C"
