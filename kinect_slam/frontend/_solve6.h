// A 6x6 linear solve shared by the frontend's native helpers (_gicp_native.cpp,
// _refine_native.cpp): Gaussian elimination with partial pivoting.
#ifndef KINECT_SLAM_SOLVE6_H
#define KINECT_SLAM_SOLVE6_H

#include <algorithm>
#include <cmath>

namespace kinect_slam {

// Solves A x = b (row-major 6x6); false on an exactly zero pivot (numpy's LinAlgError) and,
// with finite_only, on a solution that is not finite.
inline bool Solve6(const double A_in[36], const double b_in[6], double x[6],
                   bool finite_only) {
  double A[36], b[6];
  std::copy(A_in, A_in + 36, A);
  std::copy(b_in, b_in + 6, b);
  for (int c = 0; c < 6; ++c) {
    int pivot = c;
    for (int r = c + 1; r < 6; ++r)
      if (std::fabs(A[6 * r + c]) > std::fabs(A[6 * pivot + c])) pivot = r;
    if (A[6 * pivot + c] == 0.0) return false;
    if (pivot != c) {
      for (int k = 0; k < 6; ++k) std::swap(A[6 * c + k], A[6 * pivot + k]);
      std::swap(b[c], b[pivot]);
    }
    for (int r = c + 1; r < 6; ++r) {
      const double f = A[6 * r + c] / A[6 * c + c];
      for (int k = c; k < 6; ++k) A[6 * r + k] -= f * A[6 * c + k];
      b[r] -= f * b[c];
    }
  }
  for (int r = 5; r >= 0; --r) {
    double sum = b[r];
    for (int k = r + 1; k < 6; ++k) sum -= A[6 * r + k] * x[k];
    x[r] = sum / A[6 * r + r];
    if (finite_only && !std::isfinite(x[r])) return false;
  }
  return true;
}

}  // namespace kinect_slam

#endif  // KINECT_SLAM_SOLVE6_H
