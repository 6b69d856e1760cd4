// The continuous attractor neural network (CANN) on an N x N torus: the dynamics of
// Eqs. 1-3 (global divisive inhibition), Euler integration, and the analytic bump of
// Eq. 4. The codebook (codebook.h) samples these bumps; it never runs the dynamics.
//
// Discretisation. Neuron (i, j) sits at (theta_i, phi_j) = (-pi + 2 pi i / N, -pi + 2 pi j / N).
// The continuum integral rho * integral(f dx') becomes the plain sum over neurons
// (each neuron covers 1/rho of the torus), so the simulated equations are
//   tau dU/dt = -U + sum_x' W(x, x') r(x') + I(x)
//   r = U^2 / (1 + k * sum_x' U^2(x'))
// with W(x, x') = J / (2 pi a^2) exp(-|x - x'|_S^2 / (2 a^2)), |.|_S the wrapped distance.
// The steady bump is r(x) = A exp(-|x - c|^2 / (2 a^2)) (Eq. 4, A below) and
// U(x) = U0 exp(-|x - c|^2 / (4 a^2)) with U0 = rho J A / 2.
#pragma once
#include <torch/torch.h>

#include <cmath>
#include <limits>

#include <string>
#include <vector>

#include "gcq/core/config.h"

namespace gcq {

struct CannConfig {
  int64_t n = 16;          // neurons per axis N; a code has D = N^2 neurons
  double tau = 1.0;        // time constant
  double a = 0.5;          // bump width (radians)
  double J = 4.0;          // recurrent strength
  // Global inhibition k. When k <= 0 it is derived from `inhibition`, the dimensionless
  // ratio 32 pi a^2 k / (J^2 rho) (a bump exists only for ratios in (0, 1]).
  double k = 0.0;
  double inhibition = 0.5;
  double dt = 0.05;        // Euler step, in the same units as tau

  template <class V>
  void visit(V& v) {  // the cann.* options (core/config.h)
    const double inf = std::numeric_limits<double>::infinity();
    v(n, "n", "neurons per torus axis N (a code has D = N^2 neurons)", int_in(2, 256));
    v(tau, "tau", "CANN time constant tau", number_in(0, inf, true));
    v(a, "a", "bump width a (radians)", number_in(0, M_PI, true));
    v(J, "J", "recurrent strength J", number_in(0, inf, true));
    v(k, "k", "global inhibition k; 0 derives it from cann.inhibition", number_in(0, inf));
    v(inhibition, "inhibition", "32 pi a^2 k / (J^2 rho) when k is derived; a bump needs (0, 1]", number_in(0, 1, true));
    v(dt, "dt", "Euler time step of the dynamics", number_in(0, inf, true));
  }
};

double cann_density(int64_t n);                 // rho = N^2 / (2 pi)^2
double cann_k(const CannConfig& c);             // k actually used
double cann_inhibition_ratio(const CannConfig& c);  // 32 pi a^2 k / (J^2 rho)
// Eq. 4's amplitude A of the firing-rate bump; throws gcq::Error naming the parameters
// when 32 pi a^2 k / (J^2 rho) > 1 (no bump exists) or a parameter is not positive.
double bump_amplitude(const CannConfig& c);
double bump_u_amplitude(const CannConfig& c);   // U0 = rho J A / 2
void validate(const CannConfig& c);             // all of the above checks

// Wrapped (shortest) signed difference x - y on the circle, in (-pi, pi].
double wrap_angle(double x);

class Cann {
 public:
  explicit Cann(const CannConfig& config);

  const CannConfig& config() const { return config_; }
  int64_t n() const { return config_.n; }
  torch::Tensor angles() const { return angles_; }  // (N,) neuron angles, float64

  // All state tensors are (..., N, N), float64; leading dimensions are independent networks.
  torch::Tensor rate(const torch::Tensor& u) const;        // Eq. 3
  torch::Tensor recurrent(const torch::Tensor& r) const;   // sum_x' W(x, x') r(x')
  torch::Tensor step(const torch::Tensor& u, const torch::Tensor& input) const;  // one Euler step

  // Analytic steady state centred at (theta, phi) (any real angles, not only neuron sites).
  torch::Tensor bump_rate(double theta, double phi) const;  // (N, N) = A exp(-d^2 / 2a^2)
  torch::Tensor bump_u(double theta, double phi) const;     // (N, N) = U0 exp(-d^2 / 4a^2)

  // Centre of a bump by the circular mean along each axis; returns {theta, phi}.
  std::pair<double, double> centre(const torch::Tensor& r) const;

  // The per-axis wrapped Gaussian factor g_c(x_i) = exp(-(x_i - c)^2_S / (2 s^2)) for
  // centres c: (C,) -> (C, N). The 2-D bump is the outer product of two such rows.
  torch::Tensor axis_profile(const torch::Tensor& centres, double s) const;

 private:
  CannConfig config_;
  torch::Tensor angles_;   // (N,)
  torch::Tensor kernel_;   // (N, N) circulant per-axis factor of W, J / (2 pi a^2) split evenly
};

// Options of the `gcq cann` demonstration.
struct CannDemoOptions {
  CannConfig cann;
  std::string out_dir = "out/cann";
  int64_t settle_steps = 400;     // steps of free dynamics after the transient input
  int64_t input_steps = 100;      // steps with the noisy transient input on
  double noise = 0.5;             // input noise, relative to the input bump's peak
  int64_t walk_steps = 4000;      // steps of the moving-bump (path-integration) run
  uint64_t seed = 0;
};

// Simulates the network and writes PNG images into out_dir: the settled bump, activity and
// convergence over time, and the grid-like firing pattern of one neuron while the bump is
// moved around the torus. Returns a short human-readable summary.
std::string cann_demo(const CannDemoOptions& options);

}  // namespace gcq
