// Native Generalized-ICP for kinect_slam/frontend/registration.py: a plain shared library that
// gicp_native.py loads with ctypes (it is not a Python module). Two entry points: ks_gicp (the
// registration, below) and ks_gicp_cloud (the cloud of a depth image it registers, described
// at the function).
//
// It computes what open3d's registration_generalized_icp computes with given covariances and a
// Tukey kernel, so that the frontend need not import open3d (0.6 s of every start) and a
// registration of the frontend's ~900-point clouds costs a fraction of open3d's time:
//   * correspondences: each source point's nearest target point (a k-d tree over the target),
//     kept when closer than max_distance; fitness = share of source points kept, inlier_rmse =
//     RMS distance of the kept pairs;
//   * one Gauss-Newton step per iteration on the residuals r = W (R p_s + t - p_t), W the
//     symmetric square root of (C_t + R C_s R^T)^-1, each of the three rows of r weighted by
//     Tukey's w(r) = (1 - (r/k)^2)^2 (0 beyond k), the Jacobian taken for a small motion
//     applied on the left, (rx, ry, rz, tx, ty, tz); the step's rotation is composed as
//     Rz(rz) Ry(ry) Rx(rx), as open3d does;
//   * the loop: correspondences at the initial guess, then up to max_iterations steps, each
//     followed by new correspondences; it stops when neither fitness nor inlier_rmse changed by
//     their relative thresholds. The correspondences returned are those of the final transform.
// A step whose normal equations cannot be solved (a zero pivot, a non-finite solution) is no
// step (the identity), as in open3d.
// Unlike open3d it transforms the source from the original points at every iteration (the same
// motion up to rounding) and runs on one thread (the GIL is released while it runs).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <new>
#include <vector>

#include "_solve6.h"

namespace {

struct KdTree {
  // A static 3-d tree: nodes split at the median of their widest axis, leaves of up to 8 points.
  struct Node {
    int32_t begin, end;  // range of `order` below this node
    int32_t left, right;  // children (-1: leaf)
    int32_t axis;
    double split;
  };
  const double* points;
  std::vector<int32_t> order;
  std::vector<Node> nodes;

  KdTree(const double* points_, int64_t count) : points(points_), order(count) {
    for (int64_t i = 0; i < count; ++i) order[i] = static_cast<int32_t>(i);
    nodes.reserve(2 * (count / 4 + 1));
    if (count) Build(0, static_cast<int32_t>(count));
  }

  int32_t Build(int32_t begin, int32_t end) {
    int32_t index = static_cast<int32_t>(nodes.size());
    nodes.push_back({begin, end, -1, -1, 0, 0.0});
    if (end - begin <= 8) return index;
    double low[3] = {1e300, 1e300, 1e300}, high[3] = {-1e300, -1e300, -1e300};
    for (int32_t i = begin; i < end; ++i) {
      const double* p = points + 3 * order[i];
      for (int a = 0; a < 3; ++a) {
        low[a] = std::min(low[a], p[a]);
        high[a] = std::max(high[a], p[a]);
      }
    }
    int axis = 0;
    for (int a = 1; a < 3; ++a)
      if (high[a] - low[a] > high[axis] - low[axis]) axis = a;
    int32_t middle = begin + (end - begin) / 2;
    const double* pts = points;
    std::nth_element(order.begin() + begin, order.begin() + middle, order.begin() + end,
                     [pts, axis](int32_t a, int32_t b) {
                       return pts[3 * a + axis] < pts[3 * b + axis];
                     });
    double split = points[3 * order[middle] + axis];
    int32_t left = Build(begin, middle);
    int32_t right = Build(middle, end);
    nodes[index].left = left;
    nodes[index].right = right;
    nodes[index].axis = axis;
    nodes[index].split = split;
    return index;
  }

  // The nearest point closer than sqrt(best_d2) (best_d2 in: the squared radius); -1 if none.
  void Nearest(int32_t node, const double* q, int32_t& best, double& best_d2) const {
    const Node& n = nodes[node];
    if (n.left < 0) {
      for (int32_t i = n.begin; i < n.end; ++i) {
        const double* p = points + 3 * order[i];
        double dx = q[0] - p[0], dy = q[1] - p[1], dz = q[2] - p[2];
        double d2 = dx * dx + dy * dy + dz * dz;
        if (d2 < best_d2 || (d2 == best_d2 && best >= 0 && order[i] < best)) {
          best_d2 = d2;
          best = order[i];
        }
      }
      return;
    }
    double diff = q[n.axis] - n.split;
    int32_t near = diff < 0 ? n.left : n.right, far = diff < 0 ? n.right : n.left;
    Nearest(near, q, best, best_d2);
    if (diff * diff <= best_d2) Nearest(far, q, best, best_d2);
  }
};

// Eigen-decomposition of a symmetric 3x3 matrix by cyclic Jacobi rotations: A = V diag(w) V^T.
void SymmetricEigen(const double A_in[9], double w[3], double V[9]) {
  double A[9];
  std::copy(A_in, A_in + 9, A);
  for (int i = 0; i < 9; ++i) V[i] = (i % 4 == 0) ? 1.0 : 0.0;
  for (int sweep = 0; sweep < 20; ++sweep) {
    double off = A[1] * A[1] + A[2] * A[2] + A[5] * A[5];
    double scale = A[0] * A[0] + A[4] * A[4] + A[8] * A[8];
    if (off <= 1e-30 * scale) break;
    for (int p = 0; p < 2; ++p) {
      for (int q = p + 1; q < 3; ++q) {
        double apq = A[3 * p + q];
        if (apq == 0.0) continue;
        double app = A[3 * p + p], aqq = A[3 * q + q];
        double theta = (aqq - app) / (2.0 * apq);
        double t = (theta >= 0 ? 1.0 : -1.0) / (std::fabs(theta) + std::sqrt(theta * theta + 1.0));
        double c = 1.0 / std::sqrt(t * t + 1.0), s = t * c;
        for (int k = 0; k < 3; ++k) {  // A <- J^T A J, columns then rows
          double akp = A[3 * k + p], akq = A[3 * k + q];
          A[3 * k + p] = c * akp - s * akq;
          A[3 * k + q] = s * akp + c * akq;
        }
        for (int k = 0; k < 3; ++k) {
          double apk = A[3 * p + k], aqk = A[3 * q + k];
          A[3 * p + k] = c * apk - s * aqk;
          A[3 * q + k] = s * apk + c * aqk;
        }
        for (int k = 0; k < 3; ++k) {  // V <- V J
          double vkp = V[3 * k + p], vkq = V[3 * k + q];
          V[3 * k + p] = c * vkp - s * vkq;
          V[3 * k + q] = s * vkp + c * vkq;
        }
      }
    }
  }
  w[0] = A[0];
  w[1] = A[4];
  w[2] = A[8];
}

// out = a * b for row-major 4x4 matrices.
void Multiply4(const double a[16], const double b[16], double out[16]) {
  double r[16];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      double s = 0.0;
      for (int k = 0; k < 4; ++k) s += a[4 * i + k] * b[4 * k + j];
      r[4 * i + j] = s;
    }
  std::copy(r, r + 16, out);
}

}  // namespace

extern "C" {

struct KsGicpRequest {
  const double* source_points;       // Ns x 3
  const double* source_covariances;  // Ns x 3 x 3
  int64_t source_count;
  const double* target_points;       // Nt x 3
  const double* target_covariances;  // Nt x 3 x 3
  int64_t target_count;
  double max_distance;
  double tukey_k;  // <= 0: no kernel (least squares)
  int32_t max_iterations;
  double relative_fitness;
  double relative_rmse;
  double transform[16];  // in: the initial T_target_source, out: the result (row-major)
  int64_t* correspondences;  // out: up to Ns (source index, target index) pairs
  int64_t correspondence_count;  // out
  double fitness;  // out
  double inlier_rmse;  // out
  int32_t iterations;  // out: steps taken
};

int ks_gicp_abi() { return 4; }

// The GICP cloud of a depth image: what registration.Gicp.make_cloud computes with numpy (that
// function is the reference; a test holds the two together). Grid cells every `step` pixels
// (the first at step / 2); a window of `window` x `window` cells around every `sample`-th cell
// away from the border; a window is kept when its centre depth is within (min_depth,
// max_depth) (compared in float, as numpy compares the float32 image), none of its depths is
// 0 and its depth span is at most its lateral extent times tan_max plus 4 sigma of Kinect
// noise; its point is the centre's, its normal the smallest eigenvector of its points'
// covariance (the closed-form trigonometric solution), turned towards the camera and kept when
// it faces the ray by more than cos_max; the covariance: ray noise, lateral pixel noise,
// sliding freedom within the plane and the plane fit's residual along the normal.
struct KsCloudRequest {
  const float* depth;  // height x width, metres, row-major
  int64_t height, width;
  double fx, fy, cx, cy;
  int32_t step, sample, window;
  double min_depth, max_depth, tan_max, cos_max;
  double lateral_sigma_px, tangent_scale, roughness_scale;
  double* points;       // out: up to capacity x 3
  double* normals;      // out: up to capacity x 3
  double* covariances;  // out: up to capacity x 3 x 3
  int64_t capacity;     // rows the outputs hold (the caller's count of windows)
  int64_t count;        // out: points written
};

static double kinect_sigma(double z) { return 0.0012 + 0.0019 * ((z - 0.4) * (z - 0.4)); }

int ks_gicp_cloud(KsCloudRequest* req) {
  const int step = req->step, sample = req->sample, k = req->window, half = k / 2;
  const int64_t h = (req->height - step / 2 + step - 1) / step;
  const int64_t w = (req->width - step / 2 + step - 1) / step;
  const int kk = k * k;
  const float min_depth = static_cast<float>(req->min_depth);
  const float max_depth = static_cast<float>(req->max_depth);
  const double two_pi_3 = 2.0 * 3.141592653589793 / 3.0;  // numpy's 2 * pi / 3
  std::vector<double> win(kk), X(kk), Y(kk);
  int64_t out = 0;
  auto cell = [&](int64_t r, int64_t c) {
    return req->depth[(step / 2 + r * step) * req->width + (step / 2 + c * step)];
  };
  for (int64_t r = half; r < h - half; r += sample) {
    for (int64_t c = half; c < w - half; c += sample) {
      const float centre_f = cell(r, c);
      if (!(centre_f > min_depth && centre_f < max_depth)) continue;
      const double centre = centre_f;
      double zmin = INFINITY, zmax = -INFINITY;
      for (int a = 0; a < k; ++a)
        for (int b = 0; b < k; ++b) {
          const double z = cell(r + a - half, c + b - half);
          win[a * k + b] = z;
          zmin = std::min(zmin, z);
          zmax = std::max(zmax, z);
        }
      const double span = centre * (k - 1) * step / req->fx;
      if (!(zmin > 0 && zmax - zmin <= span * req->tan_max + 4 * kinect_sigma(centre))) continue;
      double mean[3] = {0, 0, 0};
      for (int a = 0; a < k; ++a)
        for (int b = 0; b < k; ++b) {
          const int i = a * k + b;
          const double u = static_cast<double>((c + b - half) * step + step / 2);
          const double v = static_cast<double>((r + a - half) * step + step / 2);
          X[i] = (u - req->cx) / req->fx * win[i];
          Y[i] = (v - req->cy) / req->fy * win[i];
          mean[0] += X[i];
          mean[1] += Y[i];
          mean[2] += win[i];
        }
      for (double& m : mean) m /= kk;
      double A[3][3] = {{0}};
      for (int i = 0; i < kk; ++i) {
        const double d[3] = {X[i] - mean[0], Y[i] - mean[1], win[i] - mean[2]};
        for (int u = 0; u < 3; ++u)
          for (int v = 0; v < 3; ++v) A[u][v] += d[u] * d[v];
      }
      for (auto& row : A)
        for (double& v : row) v /= kk;
      // registration._smallest_eigen
      const double a00 = A[0][0], a11 = A[1][1], a22 = A[2][2];
      const double a01 = A[0][1], a02 = A[0][2], a12 = A[1][2];
      const double qm = (a00 + a11 + a22) / 3;
      const double p1 = a01 * a01 + a02 * a02 + a12 * a12;
      const double p2 = (a00 - qm) * (a00 - qm) + (a11 - qm) * (a11 - qm) + (a22 - qm) * (a22 - qm)
                        + 2 * p1;
      const double pm = std::sqrt(std::max(p2 / 6, 1e-30));
      const double b00 = (a00 - qm) / pm, b11 = (a11 - qm) / pm, b22 = (a22 - qm) / pm;
      const double b01 = a01 / pm, b02 = a02 / pm, b12 = a12 / pm;
      const double det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
                         + b02 * (b01 * b12 - b11 * b02);
      const double phi = std::acos(std::min(std::max(det / 2, -1.0), 1.0)) / 3;
      const double lam = qm + 2 * pm * std::cos(phi + two_pi_3);
      const double rows3[3][3] = {{a00 - lam, a01, a02}, {a01, a11 - lam, a12},
                                  {a02, a12, a22 - lam}};
      const int pairs[3][2] = {{0, 1}, {0, 2}, {1, 2}};
      double best[3] = {0, 0, 0}, best_norm = -1.0;
      for (const auto& pair : pairs) {
        const double* x = rows3[pair[0]];
        const double* y = rows3[pair[1]];
        const double cr[3] = {x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2],
                              x[0] * y[1] - x[1] * y[0]};
        const double norm = std::sqrt(cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]);
        if (norm > best_norm) {
          best_norm = norm;
          std::copy(cr, cr + 3, best);
        }
      }
      double n[3];
      for (int u = 0; u < 3; ++u) n[u] = best[u] / std::max(best_norm, 1e-30);
      const double lambda = std::max(lam, 0.0);
      const int centre_index = kk / 2;
      const double p[3] = {X[centre_index], Y[centre_index], win[centre_index]};
      const double range = std::sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
      const double ray[3] = {p[0] / range, p[1] / range, p[2] / range};
      const double cos_inc = n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2];
      const double sign = cos_inc > 0 ? 1.0 : (cos_inc < 0 ? -1.0 : 0.0);
      for (double& v : n) v *= -sign;
      if (!(std::fabs(cos_inc) > req->cos_max)) continue;
      if (out >= req->capacity) return 2;
      const double zz = p[2];
      const double sr = kinect_sigma(zz) * range / zz;
      const double var_ray = sr * sr;
      const double sl = req->lateral_sigma_px * zz / req->fx;
      const double var_lat = sl * sl;
      const double st = zz * step * sample / req->fx * req->tangent_scale;
      const double var_tan = st * st;
      const double var_n = req->roughness_scale * lambda;
      double* C = req->covariances + 9 * out;
      for (int u = 0; u < 3; ++u)
        for (int v = 0; v < 3; ++v)
          C[3 * u + v] = (var_ray - var_lat) * (ray[u] * ray[v]) + (var_n - var_tan) * (n[u] * n[v])
                         + (u == v ? var_lat + var_tan : 0.0);
      std::copy(p, p + 3, req->points + 3 * out);
      std::copy(n, n + 3, req->normals + 3 * out);
      ++out;
    }
  }
  req->count = out;
  return 0;
}

// A rolling-shutter frame's points moved to the middle row's time: what geometry.deskew_points
// computes with numpy (the reference; a test holds the two together), to first order in the
// turn within the readout, for a camera turning at omega (rad/s, body frame). Row r is read
// (r + 0.5 - height / 2) * readout_s / height after the middle row; a point's row is rows[i]
// (a keypoint's image row) or, when rows is null, that of its projection, fy y / z + cy. With
// a = t omega: P + a x P; a normal N + a x N, made unit again; a covariance C + WC + (WC)^T
// with W = [a]x (each sum in numpy's order), all in place. normals and covariances may be null.
void ks_deskew(double* points, double* normals, double* covariances, int64_t count,
               const double* rows, double fy, double cy, double height, double readout_s,
               const double omega[3]) {
  const double per_row = readout_s / height;
  for (int64_t i = 0; i < count; ++i) {
    double* p = points + 3 * i;
    const double row = rows ? rows[i] : fy * p[1] / p[2] + cy;
    const double t = (row + 0.5 - height / 2.0) * per_row;
    const double a[3] = {t * omega[0], t * omega[1], t * omega[2]};
    const double ap[3] = {a[1] * p[2] - a[2] * p[1], a[2] * p[0] - a[0] * p[2],
                          a[0] * p[1] - a[1] * p[0]};
    for (int k = 0; k < 3; ++k) p[k] += ap[k];
    if (normals) {
      double* n = normals + 3 * i;
      const double m[3] = {n[0] + (a[1] * n[2] - a[2] * n[1]), n[1] + (a[2] * n[0] - a[0] * n[2]),
                           n[2] + (a[0] * n[1] - a[1] * n[0])};
      const double length = std::sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
      for (int k = 0; k < 3; ++k) n[k] = m[k] / length;
    }
    if (covariances) {
      double* C = covariances + 9 * i;
      const double W[9] = {0.0, -a[2], a[1], a[2], 0.0, -a[0], -a[1], a[0], 0.0};
      double WC[9];
      for (int u = 0; u < 3; ++u)
        for (int v = 0; v < 3; ++v)
          WC[3 * u + v] = W[3 * u] * C[v] + W[3 * u + 1] * C[3 + v] + W[3 * u + 2] * C[6 + v];
      for (int u = 0; u < 3; ++u)
        for (int v = 0; v < 3; ++v) C[3 * u + v] = C[3 * u + v] + WC[3 * u + v] + WC[3 * v + u];
    }
  }
}

// The point-to-plane information of a registration at T (row-major T_target_source) over its
// `count` correspondences (source index, target index): what registration.Gicp.information
// computes with numpy (the reference; a test holds the two together). For each: q = R p_s + t,
// d = (q - p_t) . n_t, var = n_t' C_t n_t + n_s' C_s n_s, z2 = d^2 / var (written out, for the
// caller's median), the Tukey weight w = (1 - z2 / k^2)^2 within k^2 (1 without a kernel), and
// H += (w / var) a a' with a = (q x n_t, n_t); H is row-major 6 x 6.
void ks_gicp_information(const double* source_points, const double* source_normals,
                         const double* source_covariances, const double* target_points,
                         const double* target_normals, const double* target_covariances,
                         const int64_t* correspondences, int64_t count, const double T[16],
                         double tukey_k, double* z2_out, double H[36]) {
  for (int k = 0; k < 36; ++k) H[k] = 0.0;
  const double k2 = tukey_k * tukey_k;
  for (int64_t c = 0; c < count; ++c) {
    const int64_t i = correspondences[2 * c], j = correspondences[2 * c + 1];
    const double* ps = source_points + 3 * i;
    const double* pt = target_points + 3 * j;
    const double* n = target_normals + 3 * j;
    const double* ns = source_normals + 3 * i;
    const double* Cs = source_covariances + 9 * i;
    const double* Ct = target_covariances + 9 * j;
    double q[3];
    for (int r = 0; r < 3; ++r)
      q[r] = ps[0] * T[4 * r] + ps[1] * T[4 * r + 1] + ps[2] * T[4 * r + 2] + T[4 * r + 3];
    const double d = (q[0] - pt[0]) * n[0] + (q[1] - pt[1]) * n[1] + (q[2] - pt[2]) * n[2];
    double var = 0.0;
    for (int u = 0; u < 3; ++u)
      for (int v = 0; v < 3; ++v)
        var += n[u] * Ct[3 * u + v] * n[v] + ns[u] * Cs[3 * u + v] * ns[v];
    const double z2 = d * d / var;
    z2_out[c] = z2;
    const double w = k2 > 0 ? (z2 < k2 ? (1 - z2 / k2) * (1 - z2 / k2) : 0.0) : 1.0;
    const double a[6] = {q[1] * n[2] - q[2] * n[1], q[2] * n[0] - q[0] * n[2],
                         q[0] * n[1] - q[1] * n[0], n[0], n[1], n[2]};
    const double scale = w / var;
    for (int u = 0; u < 6; ++u)
      for (int v = u; v < 6; ++v) H[6 * u + v] += scale * a[u] * a[v];
  }
  for (int u = 0; u < 6; ++u)
    for (int v = 0; v < u; ++v) H[6 * u + v] = H[6 * v + u];
}

// 0: done; 1: out of memory.
int ks_gicp(KsGicpRequest* rq) {
  try {
    const int64_t ns = rq->source_count;
    KdTree tree(rq->target_points, rq->target_count);
    std::vector<double> moved(3 * ns), moved_cov(9 * ns);
    std::vector<int32_t> match(ns);
    double T[16];
    std::copy(rq->transform, rq->transform + 16, T);
    const double r2max = rq->max_distance * rq->max_distance;

    // correspondences at T: fills moved, moved_cov, match; returns (fitness, rmse, count)
    auto associate = [&](double& fitness, double& rmse) -> int64_t {
      int64_t count = 0;
      double error2 = 0.0;
      for (int64_t i = 0; i < ns; ++i) {
        const double* p = rq->source_points + 3 * i;
        double* q = &moved[3 * i];
        for (int r = 0; r < 3; ++r)
          q[r] = T[4 * r] * p[0] + T[4 * r + 1] * p[1] + T[4 * r + 2] * p[2] + T[4 * r + 3];
        const double* C = rq->source_covariances + 9 * i;
        double RC[9];
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c)
            RC[3 * r + c] = T[4 * r] * C[c] + T[4 * r + 1] * C[3 + c] + T[4 * r + 2] * C[6 + c];
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c)
            moved_cov[9 * i + 3 * r + c] =
                RC[3 * r] * T[4 * c] + RC[3 * r + 1] * T[4 * c + 1] + RC[3 * r + 2] * T[4 * c + 2];
        int32_t best = -1;
        double best_d2 = r2max;
        if (rq->target_count) tree.Nearest(0, q, best, best_d2);
        match[i] = best;
        if (best >= 0) {
          ++count;
          error2 += best_d2;
        }
      }
      fitness = ns ? static_cast<double>(count) / static_cast<double>(ns) : 0.0;
      rmse = count ? std::sqrt(error2 / static_cast<double>(count)) : 0.0;
      return count;
    };

    double fitness = 0.0, rmse = 0.0;
    int64_t count = associate(fitness, rmse);
    int32_t iterations = 0;
    const double k = rq->tukey_k;
    for (int32_t iteration = 0; iteration < rq->max_iterations; ++iteration) {
      double H[36] = {0}, g[6] = {0};
      for (int64_t i = 0; i < ns; ++i) {
        int32_t j = match[i];
        if (j < 0) continue;
        const double* vs = &moved[3 * i];
        const double* vt = rq->target_points + 3 * j;
        const double* Cs = &moved_cov[9 * i];
        const double* Ct = rq->target_covariances + 9 * j;
        double M[9], w[3], V[9];
        for (int e = 0; e < 9; ++e) M[e] = Cs[e] + Ct[e];
        SymmetricEigen(M, w, V);
        double W[9];  // V diag(w^-1/2) V^T
        double inv_sqrt[3];
        for (int e = 0; e < 3; ++e) inv_sqrt[e] = 1.0 / std::sqrt(std::max(w[e], 1e-300));
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c)
            W[3 * r + c] = V[3 * r] * inv_sqrt[0] * V[3 * c] +
                           V[3 * r + 1] * inv_sqrt[1] * V[3 * c + 1] +
                           V[3 * r + 2] * inv_sqrt[2] * V[3 * c + 2];
        double d[3] = {vs[0] - vt[0], vs[1] - vt[1], vs[2] - vt[2]};
        for (int r = 0; r < 3; ++r) {
          const double* Wr = W + 3 * r;
          double res = Wr[0] * d[0] + Wr[1] * d[1] + Wr[2] * d[2];
          double weight = 1.0;
          if (k > 0) {
            double e = std::fabs(res);
            if (e > k) continue;
            double t = 1.0 - (e / k) * (e / k);
            weight = t * t;
          }
          // row r of W [-[vs]x | I]: -[vs]x = [[0, vz, -vy], [-vz, 0, vx], [vy, -vx, 0]]
          double J[6] = {-Wr[1] * vs[2] + Wr[2] * vs[1], Wr[0] * vs[2] - Wr[2] * vs[0],
                         -Wr[0] * vs[1] + Wr[1] * vs[0], Wr[0], Wr[1], Wr[2]};
          for (int a = 0; a < 6; ++a) {
            g[a] += J[a] * weight * res;
            for (int b = 0; b < 6; ++b) H[6 * a + b] += J[a] * weight * J[b];
          }
        }
      }
      double x[6] = {0}, minus_g[6];
      for (int a = 0; a < 6; ++a) minus_g[a] = -g[a];
      double update[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
      if (count > 0 && kinect_slam::Solve6(H, minus_g, x, true)) {
        double cx = std::cos(x[0]), sx = std::sin(x[0]), cy = std::cos(x[1]),
               sy = std::sin(x[1]), cz = std::cos(x[2]), sz = std::sin(x[2]);
        // Rz Ry Rx
        double R[9] = {cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
                       sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
                       -sy,     cy * sx,                cy * cx};
        for (int r = 0; r < 3; ++r) {
          for (int c = 0; c < 3; ++c) update[4 * r + c] = R[3 * r + c];
          update[4 * r + 3] = x[3 + r];
        }
      }
      Multiply4(update, T, T);
      ++iterations;
      double previous_fitness = fitness, previous_rmse = rmse;
      count = associate(fitness, rmse);
      if (std::fabs(previous_fitness - fitness) < rq->relative_fitness &&
          std::fabs(previous_rmse - rmse) < rq->relative_rmse)
        break;
    }
    int64_t n = 0;
    for (int64_t i = 0; i < ns; ++i)
      if (match[i] >= 0) {
        rq->correspondences[2 * n] = i;
        rq->correspondences[2 * n + 1] = match[i];
        ++n;
      }
    std::copy(T, T + 16, rq->transform);
    rq->correspondence_count = n;
    rq->fitness = fitness;
    rq->inlier_rmse = rmse;
    rq->iterations = iterations;
    return 0;
  } catch (const std::bad_alloc&) {
    return 1;
  }
}

}  // extern "C"
