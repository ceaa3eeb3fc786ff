// Native hypothesis scoring for kinect_slam/frontend/ransac.py: a plain shared library that
// ransac_native.py loads with ctypes (it is not a Python module). One entry point,
// ks_ransac_counts.
//
// A RANSAC round fits the rigid motion of each of its minimal samples (three matches) and
// counts the matches each motion brings within their threshold. RigidRansac.estimate does that
// with numpy over a batch of 64 samples: a batched SVD and a batched matrix product, nearly all
// of it numpy's per-call and per-matrix overhead (2026-12-25, a teddy odometry run: 169 calls
// of estimate, 352 ms, median 1.3 ms). Here a round of 64 samples of 100-1000 matches takes
// 60-160 us. Only the counts come back: estimate fits the sample they rank best again with
// numpy, scores it and refits on its inliers as before: the motion and the inliers it returns
// are numpy's fit of that sample (teddy and fr1/rpy gave the same trajectories to the bit,
// odometry and full SLAM, two seeds; see below for where the counts can differ).
//
// The fit of a sample is the least-squares rotation of Horn's quaternion method (Horn 1987):
// the top eigenvector of the symmetric 4x4 matrix N built from the cross-covariance of the
// centred points (ransac.fit_horn), here by cyclic Jacobi rotations to convergence. For three
// points that are not collinear the least-squares rotation is unique, so it is Umeyama's
// (ransac.fit_umeyama's) to rounding, and so are the counts, but where rounding moves a match
// across its threshold: a thin triangle's fit amplifies rounding, and one sample in about 4000
// of fr1/rpy counted one match fewer (test_ransac). For a degenerate sample (collinear or
// repeated points) the rotation about the line is arbitrary in both, and so is its count; it
// is never a good sample.
//
// It runs on one thread (ctypes releases the GIL).
#include <cmath>
#include <cstdint>
#include <new>
#include <vector>

namespace {

// The eigenvector of the largest eigenvalue of the symmetric 4x4 matrix a (destroyed), by
// cyclic Jacobi rotations (each zeroes one off-diagonal entry) until the off-diagonal part is
// negligible against the whole.
void TopEigenvector(double a[4][4], double out[4]) {
  double v[4][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}, {0, 0, 0, 1}};
  double total = 0.0;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) total += a[i][j] * a[i][j];
  for (int sweep = 0; sweep < 50; ++sweep) {
    double off = 0.0;
    for (int p = 0; p < 4; ++p)
      for (int q = p + 1; q < 4; ++q) off += a[p][q] * a[p][q];
    if (off <= 1e-36 * total || off == 0.0) break;
    for (int p = 0; p < 4; ++p) {
      for (int q = p + 1; q < 4; ++q) {
        if (a[p][q] == 0.0) continue;
        const double theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
        const double t = (theta >= 0.0 ? 1.0 : -1.0) /
                         (std::fabs(theta) + std::sqrt(theta * theta + 1.0));
        const double c = 1.0 / std::sqrt(t * t + 1.0), s = t * c;
        for (int k = 0; k < 4; ++k) {  // columns p and q: A J
          const double kp = a[k][p], kq = a[k][q];
          a[k][p] = c * kp - s * kq;
          a[k][q] = s * kp + c * kq;
        }
        for (int k = 0; k < 4; ++k) {  // rows p and q: J^T (A J)
          const double pk = a[p][k], qk = a[q][k];
          a[p][k] = c * pk - s * qk;
          a[q][k] = s * pk + c * qk;
        }
        for (int k = 0; k < 4; ++k) {  // the eigenvectors: V J
          const double kp = v[k][p], kq = v[k][q];
          v[k][p] = c * kp - s * kq;
          v[k][q] = s * kp + c * kq;
        }
      }
    }
  }
  int top = 0;
  for (int i = 1; i < 4; ++i)
    if (a[i][i] > a[top][top]) top = i;
  for (int i = 0; i < 4; ++i) out[i] = v[i][top];
}

// R (row-major 3x3) and t with R s + t ~ t' for the three (source, target) point pairs.
void FitThree(const double* s[3], const double* d[3], double R[9], double t[3]) {
  double ms[3], md[3];
  for (int k = 0; k < 3; ++k) {
    ms[k] = (s[0][k] + s[1][k] + s[2][k]) / 3.0;
    md[k] = (d[0][k] + d[1][k] + d[2][k]) / 3.0;
  }
  double S[3][3] = {{0, 0, 0}, {0, 0, 0}, {0, 0, 0}};  // S_ij = sum (s - ms)_i (d - md)_j
  for (int p = 0; p < 3; ++p)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) S[i][j] += (s[p][i] - ms[i]) * (d[p][j] - md[j]);
  const double xx = S[0][0], xy = S[0][1], xz = S[0][2];
  const double yx = S[1][0], yy = S[1][1], yz = S[1][2];
  const double zx = S[2][0], zy = S[2][1], zz = S[2][2];
  double N[4][4] = {{xx + yy + zz, yz - zy, zx - xz, xy - yx},
                    {yz - zy, xx - yy - zz, xy + yx, zx + xz},
                    {zx - xz, xy + yx, -xx + yy - zz, yz + zy},
                    {xy - yx, zx + xz, yz + zy, -xx - yy + zz}};
  double q[4];
  TopEigenvector(N, q);
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - z * w);     R[2] = 2 * (x * z + y * w);
  R[3] = 2 * (x * y + z * w);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - x * w);
  R[6] = 2 * (x * z - y * w);     R[7] = 2 * (y * z + x * w);     R[8] = 1 - 2 * (x * x + y * y);
  for (int i = 0; i < 3; ++i)
    t[i] = md[i] - (R[3 * i] * ms[0] + R[3 * i + 1] * ms[1] + R[3 * i + 2] * ms[2]);
}

// How many of the n points R s + t brings within threshold_sq (squared) of their target d.
int64_t Count(const double* R, const double* t, const double* __restrict sx,
              const double* __restrict sy, const double* __restrict sz,
              const double* __restrict dx, const double* __restrict dy,
              const double* __restrict dz, const double* __restrict threshold_sq, int64_t n) {
  const double r0 = R[0], r1 = R[1], r2 = R[2], r3 = R[3], r4 = R[4], r5 = R[5], r6 = R[6],
               r7 = R[7], r8 = R[8], t0 = t[0], t1 = t[1], t2 = t[2];
  double count = 0.0;  // a sum of ones, exact; a double, so that GCC vectorizes the loop
  for (int64_t i = 0; i < n; ++i) {
    const double ex = r0 * sx[i] + r1 * sy[i] + r2 * sz[i] + t0 - dx[i];
    const double ey = r3 * sx[i] + r4 * sy[i] + r5 * sz[i] + t1 - dy[i];
    const double ez = r6 * sx[i] + r7 * sy[i] + r8 * sz[i] + t2 - dz[i];
    count += (ex * ex + ey * ey + ez * ez < threshold_sq[i]) ? 1.0 : 0.0;
  }
  return static_cast<int64_t>(count);
}

}  // namespace

extern "C" {

int ks_ransac_abi() { return 1; }

// source, target: n x 3 (row-major) matched points; threshold_sq: n squared inlier distances;
// samples: m x 3 indices into them. counts[h] = the number of matches i with
// ||R_h source_i + t_h - target_i||^2 < threshold_sq_i, (R_h, t_h) the fit of sample h.
// Returns 0; 1 when a sample index is outside [0, n); 2 when out of memory.
int ks_ransac_counts(const double* source, const double* target, const double* threshold_sq,
                     int64_t n, const int64_t* samples, int64_t m, int64_t* counts) {
  for (int64_t k = 0; k < 3 * m; ++k)
    if (samples[k] < 0 || samples[k] >= n) return 1;
  std::vector<double> columns;  // the points by coordinate, so the scoring loop vectorizes
  try {
    columns.resize(6 * static_cast<size_t>(n));
  } catch (const std::bad_alloc&) {
    return 2;
  }
  double* sx = columns.data();
  double* sy = sx + n;
  double* sz = sy + n;
  double* dx = sz + n;
  double* dy = dx + n;
  double* dz = dy + n;
  for (int64_t i = 0; i < n; ++i) {
    sx[i] = source[3 * i]; sy[i] = source[3 * i + 1]; sz[i] = source[3 * i + 2];
    dx[i] = target[3 * i]; dy[i] = target[3 * i + 1]; dz[i] = target[3 * i + 2];
  }
  for (int64_t h = 0; h < m; ++h) {
    const double* s[3];
    const double* d[3];
    for (int k = 0; k < 3; ++k) {
      s[k] = source + 3 * samples[3 * h + k];
      d[k] = target + 3 * samples[3 * h + k];
    }
    double R[9], t[3];
    FitThree(s, d, R, t);
    counts[h] = Count(R, t, sx, sy, sz, dx, dy, dz, threshold_sq, n);
  }
  return 0;
}

}  // extern "C"
