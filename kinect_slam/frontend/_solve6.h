// A small linear solve shared by the frontend's native helpers (_gicp_native.cpp: 6x6,
// _refine_native.cpp: 6x6, 9x9 with a rolling shutter's angular velocity): Gaussian
// elimination with partial pivoting.
#ifndef KINECT_SLAM_SOLVE6_H
#define KINECT_SLAM_SOLVE6_H

#include <algorithm>
#include <cmath>

namespace kinect_slam {

// Solves A x = b (row-major NxN); false on an exactly zero pivot (numpy's LinAlgError) and,
// with finite_only, on a solution that is not finite.
template <int N>
inline bool Solve(const double A_in[N * N], const double b_in[N], double x[N],
                  bool finite_only) {
  double A[N * N], b[N];
  std::copy(A_in, A_in + N * N, A);
  std::copy(b_in, b_in + N, b);
  for (int c = 0; c < N; ++c) {
    int pivot = c;
    for (int r = c + 1; r < N; ++r)
      if (std::fabs(A[N * r + c]) > std::fabs(A[N * pivot + c])) pivot = r;
    if (A[N * pivot + c] == 0.0) return false;
    if (pivot != c) {
      for (int k = 0; k < N; ++k) std::swap(A[N * c + k], A[N * pivot + k]);
      std::swap(b[c], b[pivot]);
    }
    for (int r = c + 1; r < N; ++r) {
      const double f = A[N * r + c] / A[N * c + c];
      for (int k = c; k < N; ++k) A[N * r + k] -= f * A[N * c + k];
      b[r] -= f * b[c];
    }
  }
  for (int r = N - 1; r >= 0; --r) {
    double sum = b[r];
    for (int k = r + 1; k < N; ++k) sum -= A[N * r + k] * x[k];
    x[r] = sum / A[N * r + r];
    if (finite_only && !std::isfinite(x[r])) return false;
  }
  return true;
}

inline bool Solve6(const double A_in[36], const double b_in[6], double x[6],
                   bool finite_only) {
  return Solve<6>(A_in, b_in, x, finite_only);
}

}  // namespace kinect_slam

#endif  // KINECT_SLAM_SOLVE6_H
