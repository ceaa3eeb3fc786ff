// Native motion-only refinement for kinect_slam/frontend/reprojection.py: a plain shared library
// that refine_native.py loads with ctypes (it is not a Python module). One entry point,
// ks_refine_pose.
//
// It computes what reprojection.refine_pose computes with numpy (that function is the
// reference and the fallback; a test holds the two together), one frame's few hundred matches
// in a few microseconds a Gauss-Newton step instead of the ~40 numpy calls of a step:
//   * residuals r_target = pi(A (R p_s + t)) - uv_target (A = the point's view, identity when
//     none is given) and, when symmetric, r_source = pi(R^T (p_t - t)) - uv_source, each kept
//     only where the point lies more than 5 cm in front of the camera that sees it;
//   * the Jacobian of each residual for the left perturbation T <- [exp(phi) | rho] T, in the
//     order (rho, phi);
//   * Huber weights on the residual's norm in units of its keypoint's pyramid scale, the
//     weight 1 / (pixel_sigma * scale)^2;
//   * the step -H^-1 g by Gaussian elimination with partial pivoting (an exactly zero pivot
//     ends the loop, as numpy's LinAlgError does); the rotation of the step by Rodrigues'
//     formula; the loop ends after `iterations` steps, when a step is shorter than
//     converged_step, or when fewer than 6 residuals remain (H is then the previous step's).
// It returns the final transform, H (6x6, (rho, phi)) and the variance of unit weight
// (the median whitened squared residual over chi^2(2)'s median); the caller reorders H and
// applies the variance factor. It runs on one thread (ctypes releases the GIL).
//
// With times_source (a rolling shutter: reprojection.refine_pose_rolling, symmetric only) the
// source's angular velocity omega is estimated too, a 9-vector (rho, phi, omega) and H 9x9:
// the source points are taken to the reference time, s + t (omega x s), before they are moved
// into the target, and the target points are seen from the source camera turned back by
// t omega, m - t (omega x m) with m = R^T (p_t - t); the omega given is also its prior, with
// omega_information on each axis.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <new>
#include <vector>

#include "_solve6.h"

namespace {

const double kChi2Median2 = 1.3863;  // reprojection.CHI2_2_MEDIAN
const double kMinDepth = 0.05;

struct Request {
  const double* points_source;  // N x 3
  const double* uv_source;      // N x 2
  const double* points_target;  // N x 3
  const double* uv_target;      // N x 2
  const double* scale_source;   // N
  const double* scale_target;   // N
  const double* view_target;    // N x 4 x 4 (row-major), or null
  int64_t count;
  double fx, fy, cx, cy;
  double pixel_sigma, huber_px, converged_step;
  int32_t iterations, symmetric;
  double transform[16];   // in: the initial T_target_source; out: the refined one
  double information[81];  // out: H, (rho, phi), 6x6 (9x9 with omega)
  double sigma0_sq;        // out
  int32_t steps;           // out: Gauss-Newton steps taken
  const double* times_source;  // N s from the reference time, or null (no rolling shutter)
  double omega[3];             // in: the start and prior; out: the estimate (rad/s)
  double omega_information;
};

void cross(const double* a, const double* b, double* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// One residual (two rows of P) into H (PxP) and g with weight w; J rows are (rho, phi[, omega]).
void accumulate(int P, const double* ju, const double* jv, const double* r, double w,
                double* H, double* g) {
  for (int a = 0; a < P; ++a) {
    const double wu = w * ju[a], wv = w * jv[a];
    for (int b = 0; b < P; ++b) H[P * a + b] += wu * ju[b] + wv * jv[b];
    g[a] += wu * r[0] + wv * r[1];
  }
}

// geometry.exp_so3: I + sin(theta) K + (1 - cos(theta)) K^2, K = [omega / theta]x; I + [omega]x
// below 1e-12 rad.
void exp_so3(const double* w, double* R) {
  const double theta = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
  double K[9];
  double a = 1.0, c = 0.0;
  if (theta < 1e-12) {
    K[0] = 0; K[1] = -w[2]; K[2] = w[1];
    K[3] = w[2]; K[4] = 0; K[5] = -w[0];
    K[6] = -w[1]; K[7] = w[0]; K[8] = 0;
  } else {
    const double x = w[0] / theta, y = w[1] / theta, z = w[2] / theta;
    K[0] = 0; K[1] = -z; K[2] = y;
    K[3] = z; K[4] = 0; K[5] = -x;
    K[6] = -y; K[7] = x; K[8] = 0;
    a = std::sin(theta);
    c = 1.0 - std::cos(theta);
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double kk = 0.0;
      for (int k = 0; k < 3; ++k) kk += K[3 * i + k] * K[3 * k + j];
      R[3 * i + j] = (i == j ? 1.0 : 0.0) + a * K[3 * i + j] + (theta < 1e-12 ? 0.0 : c * kk);
    }
}

double median(std::vector<double>& values) {
  const size_t n = values.size(), mid = n / 2;
  std::nth_element(values.begin(), values.begin() + mid, values.end());
  const double upper = values[mid];
  if (n % 2) return upper;
  const double lower = *std::max_element(values.begin(), values.begin() + mid);
  return (lower + upper) / 2.0;
}

// The pinhole projection's derivative at a camera point q: d pi / d q = [[a, 0, cu], [0, b, cv]]
// (a = fx / z, cu = -fx x / z^2, ...), and 1 / z for the projection itself.
struct Projection {
  double iz, a, b, cu, cv;
  Projection(const double* q, double fx, double fy) {
    iz = 1.0 / q[2];
    a = fx * iz;
    b = fy * iz;
    cu = -a * q[0] * iz;
    cv = -b * q[1] * iz;
  }
};

}  // namespace

extern "C" {

int ks_refine_abi() { return 2; }

int ks_refine_pose(Request* req) {
  try {
    const int64_t n = req->count;
    const double* times = req->times_source;
    const int P = times ? 9 : 6, S = 2 * P + 3;  // parameters; a residual's row: ju, jv, r, level
    if (times && !req->symmetric) return 2;
    double T[16];
    std::copy(req->transform, req->transform + 16, T);
    double w[3] = {req->omega[0], req->omega[1], req->omega[2]};
    double H[81] = {0.0};
    double sigma0_sq = 1.0;
    const double weight_scale = 1.0 / (req->pixel_sigma * req->pixel_sigma);
    std::vector<double> norms;
    norms.reserve(2 * n);
    std::vector<double> rows;  // per residual: ju[P], jv[P], r[2], level
    rows.reserve(2 * n * S);
    int steps = 0;
    for (int iteration = 0; iteration < req->iterations; ++iteration) {
      const double R[9] = {T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]};
      const double t[3] = {T[3], T[7], T[11]};
      rows.clear();
      for (int64_t i = 0; i < n; ++i) {  // target-image residuals
        const double* measured = req->points_source + 3 * i;
        double s[3] = {measured[0], measured[1], measured[2]};
        if (times) {  // at the reference time: s + dt (omega x s)
          double turn[3];
          cross(w, measured, turn);
          for (int k = 0; k < 3; ++k) s[k] += times[i] * turn[k];
        }
        double p[3], q[3];
        for (int k = 0; k < 3; ++k)
          p[k] = R[3 * k] * s[0] + R[3 * k + 1] * s[1] + R[3 * k + 2] * s[2] + t[k];
        const double* V = req->view_target ? req->view_target + 16 * i : nullptr;
        if (V) {
          for (int k = 0; k < 3; ++k)
            q[k] = V[4 * k] * p[0] + V[4 * k + 1] * p[1] + V[4 * k + 2] * p[2] + V[4 * k + 3];
        } else {
          std::copy(p, p + 3, q);
        }
        if (!(q[2] > kMinDepth)) continue;
        const Projection pr(q, req->fx, req->fy);
        double mu[3], mv[3];
        if (V) {
          for (int k = 0; k < 3; ++k) {
            mu[k] = pr.a * V[k] + pr.cu * V[8 + k];
            mv[k] = pr.b * V[4 + k] + pr.cv * V[8 + k];
          }
        } else {
          mu[0] = pr.a; mu[1] = 0.0; mu[2] = pr.cu;
          mv[0] = 0.0; mv[1] = pr.b; mv[2] = pr.cv;
        }
        double row[21];
        double* ju = row;
        double* jv = row + P;
        std::copy(mu, mu + 3, ju);
        cross(p, mu, ju + 3);
        std::copy(mv, mv + 3, jv);
        cross(p, mv, jv + 3);
        if (times) {  // d / d omega = (mu R) [-dt [s]x] = -dt ((R^T mu) x s), s as measured
          double muR[3], mvR[3];
          for (int k = 0; k < 3; ++k) {
            muR[k] = mu[0] * R[k] + mu[1] * R[3 + k] + mu[2] * R[6 + k];
            mvR[k] = mv[0] * R[k] + mv[1] * R[3 + k] + mv[2] * R[6 + k];
          }
          cross(muR, measured, ju + 6);
          cross(mvR, measured, jv + 6);
          for (int k = 6; k < 9; ++k) { ju[k] *= -times[i]; jv[k] *= -times[i]; }
        }
        row[2 * P] = req->fx * q[0] * pr.iz + req->cx - req->uv_target[2 * i];
        row[2 * P + 1] = req->fy * q[1] * pr.iz + req->cy - req->uv_target[2 * i + 1];
        row[2 * P + 2] = req->scale_target[i];
        rows.insert(rows.end(), row, row + S);
      }
      if (req->symmetric) {  // source-image residuals: q2 = R^T (p_t - t)
        for (int64_t i = 0; i < n; ++i) {
          const double* pt = req->points_target + 3 * i;
          const double d[3] = {pt[0] - t[0], pt[1] - t[1], pt[2] - t[2]};
          double m[3], q[3];
          for (int k = 0; k < 3; ++k) m[k] = R[k] * d[0] + R[3 + k] * d[1] + R[6 + k] * d[2];
          std::copy(m, m + 3, q);
          if (times) {  // seen at the row's time: m - dt (omega x m)
            double turn[3];
            cross(w, m, turn);
            for (int k = 0; k < 3; ++k) q[k] -= times[i] * turn[k];
          }
          if (!(q[2] > kMinDepth)) continue;
          const Projection pr(q, req->fx, req->fy);
          double mu[3], mv[3];  // d pi / d q times R^T: rows of R^T are R's columns
          for (int k = 0; k < 3; ++k) {
            mu[k] = pr.a * R[3 * k] + pr.cu * R[3 * k + 2];
            mv[k] = pr.b * R[3 * k + 1] + pr.cv * R[3 * k + 2];
          }
          double row[21];
          double* ju = row;
          double* jv = row + P;
          for (int k = 0; k < 3; ++k) { ju[k] = -mu[k]; jv[k] = -mv[k]; }
          cross(mu, pt, ju + 3);
          cross(mv, pt, jv + 3);
          if (times) {  // d / d omega = d pi / d q  dt [m]x = dt ((d pi / d q) x m)
            const double du[3] = {pr.a, 0.0, pr.cu}, dv[3] = {0.0, pr.b, pr.cv};
            cross(du, m, ju + 6);
            cross(dv, m, jv + 6);
            for (int k = 6; k < 9; ++k) { ju[k] *= times[i]; jv[k] *= times[i]; }
          }
          row[2 * P] = req->fx * q[0] * pr.iz + req->cx - req->uv_source[2 * i];
          row[2 * P + 1] = req->fy * q[1] * pr.iz + req->cy - req->uv_source[2 * i + 1];
          row[2 * P + 2] = req->scale_source[i];
          rows.insert(rows.end(), row, row + S);
        }
      }
      const size_t residuals = rows.size() / S;
      if (residuals < static_cast<size_t>(P)) break;
      double g[9] = {0.0};
      std::fill(H, H + 81, 0.0);
      norms.clear();
      for (size_t k = 0; k < residuals; ++k) {
        const double* row = rows.data() + S * k;
        const double* r = row + 2 * P;
        const double level = r[2];
        const double norm = std::sqrt(r[0] * r[0] + r[1] * r[1]) / level;
        const double huber = norm <= req->huber_px ? 1.0
                                                   : req->huber_px / std::max(norm, 1e-12);
        accumulate(P, row, row + P, r, weight_scale / (level * level) * huber, H, g);
        const double whitened = norm / req->pixel_sigma;
        norms.push_back(whitened * whitened);
      }
      sigma0_sq = median(norms) / kChi2Median2;
      if (times) {  // the prior on omega
        for (int k = 6; k < 9; ++k) {
          H[9 * k + k] += req->omega_information;
          g[k] += req->omega_information * (w[k - 6] - req->omega[k - 6]);
        }
      }
      double delta[9], minus_g[9];
      for (int k = 0; k < P; ++k) minus_g[k] = -g[k];
      if (!(times ? kinect_slam::Solve<9>(H, minus_g, delta, false)
                  : kinect_slam::Solve6(H, minus_g, delta, false)))
        break;
      if (times)
        for (int k = 0; k < 3; ++k) w[k] += delta[6 + k];
      double dR[9], next[16];
      exp_so3(delta + 3, dR);
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 4; ++j) {
          next[4 * i + j] = dR[3 * i] * T[j] + dR[3 * i + 1] * T[4 + j] + dR[3 * i + 2] * T[8 + j]
                            + (j == 3 ? delta[i] : 0.0);
        }
      }
      std::copy(next, next + 12, T);
      ++steps;
      double step = 0.0;
      for (int k = 0; k < 6; ++k) step += delta[k] * delta[k];
      if (std::sqrt(step) < req->converged_step) break;
    }
    std::copy(T, T + 16, req->transform);
    std::copy(H, H + P * P, req->information);
    std::copy(w, w + 3, req->omega);
    req->sigma0_sq = sigma0_sq;
    req->steps = steps;
    return 0;
  } catch (const std::bad_alloc&) {
    return 1;
  }
}

}  // extern "C"
