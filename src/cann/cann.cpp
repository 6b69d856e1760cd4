// The CANN of cann.h: checks of the constants, the analytic bump of Eq. 4, the separable
// Euler step, and the `gcq cann` demonstration (a bump settling from a noisy input, Eq. 5,
// and a bump carried along an agent's path, which gives a grid-like firing map).
// Left out: the codebook, which samples the analytic bumps, and the slow loop-based
// reference step, which lives in tests/test_cann.cpp.
#include "gcq/cann/cann.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <iomanip>
#include <random>
#include <sstream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"

namespace gcq {

namespace {

constexpr double kTwoPi = 2.0 * M_PI;

bool positive(double x) { return std::isfinite(x) && x > 0; }

// One function holds every check so validate(), bump_amplitude() and the constructor
// cannot drift apart; `op` names whichever of them the caller used.
void check_config(const CannConfig& c, const char* op) {
  GCQ_CHECK(c.n >= 2, op, "expected n >= 2 neurons per axis, got n = " << c.n);
  GCQ_CHECK(positive(c.tau), op, "expected tau > 0, got tau = " << c.tau);
  GCQ_CHECK(positive(c.a), op, "expected a bump width a > 0, got a = " << c.a);
  GCQ_CHECK(positive(c.J), op, "expected a recurrent strength J > 0, got J = " << c.J);
  GCQ_CHECK(positive(c.dt), op, "expected an Euler step dt > 0, got dt = " << c.dt);
  // Beyond dt = 2 tau the Euler step of the leak term alone, u (1 - dt / tau), diverges.
  GCQ_CHECK(c.dt < 2.0 * c.tau, op,
            "expected dt < 2 tau (Euler diverges beyond), got dt = " << c.dt << ", tau = " << c.tau);
  if (!(c.k > 0)) {
    GCQ_CHECK(std::isfinite(c.inhibition) && c.inhibition > 0 && c.inhibition <= 1, op,
              "k <= 0 means k is derived from inhibition = 32 pi a^2 k / (J^2 rho), which must lie in (0, 1]; got "
              "inhibition = " << c.inhibition << " (k = " << c.k << ")");
  }
  const double ratio = cann_inhibition_ratio(c);
  const double rho = cann_density(c.n);
  const double k_max = c.J * c.J * rho / (32.0 * M_PI * c.a * c.a);
  GCQ_CHECK(std::isfinite(ratio) && ratio <= 1.0, op,
            "no bump exists: expected the inhibition ratio 32 pi a^2 k / (J^2 rho) <= 1, got ratio = "
                << ratio << " with k = " << cann_k(c) << ", a = " << c.a << ", J = " << c.J << ", N = " << c.n
                << " (rho = N^2 / (2 pi)^2 = " << rho << "); the largest admissible k is " << k_max
                << " (or raise J or N, or narrow a)");
}

void check_state(const torch::Tensor& t, int64_t n, const char* op, const char* name) {
  GCQ_CHECK(t.defined() && t.dim() >= 2 && t.size(-2) == n && t.size(-1) == n &&
                t.scalar_type() == torch::kFloat64,
            op, "expected " << name << " of shape (..., " << n << ", " << n << ") float64, got "
                            << (t.defined() ? shape_str(t.sizes()) + " " + dtype_str(t.scalar_type())
                                            : std::string("an undefined tensor")));
}

// Elementwise wrap into (-pi, pi], the tensor twin of wrap_angle.
torch::Tensor wrap_tensor(const torch::Tensor& x) { return M_PI - torch::remainder(M_PI - x, kTwoPi); }

// Circular means of the two marginals: r (B, N, N) -> (B, 2) as (theta, phi).
torch::Tensor decode_centres(const torch::Tensor& angles, const torch::Tensor& r) {
  const auto s = torch::sin(angles), c = torch::cos(angles);  // (N,)
  const auto m_theta = r.sum(-1), m_phi = r.sum(-2);           // (B, N) each
  return torch::stack({torch::atan2(m_theta.matmul(s), m_theta.matmul(c)),
                       torch::atan2(m_phi.matmul(s), m_phi.matmul(c))},
                      -1);
}

// Bumps peak * g(theta_i - theta_b) g(phi_j - phi_b) for B centres: (B,), (B,) -> (B, N, N).
torch::Tensor bumps_at(const Cann& cann, const torch::Tensor& theta, const torch::Tensor& phi, double peak, double s) {
  return peak * cann.axis_profile(theta, s).unsqueeze(2) * cann.axis_profile(phi, s).unsqueeze(1);
}

double torus_distance(double dtheta, double dphi) {
  return std::hypot(wrap_angle(dtheta), wrap_angle(dphi));
}

}  // namespace

// ---------------------------------------------------------------------------- constants

double cann_density(int64_t n) { return static_cast<double>(n) * static_cast<double>(n) / (kTwoPi * kTwoPi); }

double cann_k(const CannConfig& c) {
  if (c.k > 0) return c.k;
  return c.inhibition * c.J * c.J * cann_density(c.n) / (32.0 * M_PI * c.a * c.a);
}

// Returned as given when k is derived, so that inhibition = 1 is exactly 1 and not 1 + eps.
double cann_inhibition_ratio(const CannConfig& c) {
  if (!(c.k > 0)) return c.inhibition;
  return 32.0 * M_PI * c.a * c.a * c.k / (c.J * c.J * cann_density(c.n));
}

double bump_amplitude(const CannConfig& c) {
  check_config(c, "gcq::bump_amplitude");
  const double root = std::sqrt(std::max(0.0, 1.0 - cann_inhibition_ratio(c)));
  return (1.0 + root) / (4.0 * M_PI * c.a * c.a * cann_k(c) * cann_density(c.n));
}

double bump_u_amplitude(const CannConfig& c) { return cann_density(c.n) * c.J * bump_amplitude(c) / 2.0; }

void validate(const CannConfig& c) { check_config(c, "gcq::validate"); }

double wrap_angle(double x) {
  double y = std::remainder(x, kTwoPi);  // [-pi, pi]
  if (y <= -M_PI) y += kTwoPi;
  return y;
}

// ---------------------------------------------------------------------------- network

Cann::Cann(const CannConfig& config) : config_(config) {
  check_config(config_, "gcq::Cann");
  const auto f64 = torch::TensorOptions().dtype(torch::kFloat64);
  angles_ = -M_PI + kTwoPi * torch::arange(config_.n, f64) / static_cast<double>(config_.n);  // (N,)
  // W(x, x') = J / (2 pi a^2) g(theta - theta') g(phi - phi'), so the sum over x' is G r G^T with
  // each G carrying sqrt(J / (2 pi a^2)): two N x N products instead of one N^2 x N^2.
  const auto d = wrap_tensor(angles_.unsqueeze(1) - angles_.unsqueeze(0));  // (N, N)
  const double scale = std::sqrt(config_.J / (kTwoPi * config_.a * config_.a));
  kernel_ = scale * torch::exp(-d * d / (2.0 * config_.a * config_.a));
}

torch::Tensor Cann::rate(const torch::Tensor& u) const {
  check_state(u, n(), "gcq::Cann::rate", "u");
  const auto u2 = u * u;
  return u2 / (1.0 + cann_k(config_) * u2.sum({-2, -1}, /*keepdim=*/true));
}

torch::Tensor Cann::recurrent(const torch::Tensor& r) const {
  check_state(r, n(), "gcq::Cann::recurrent", "r");
  return torch::matmul(torch::matmul(kernel_, r), kernel_.t());
}

torch::Tensor Cann::step(const torch::Tensor& u, const torch::Tensor& input) const {
  const char* op = "gcq::Cann::step";
  check_state(u, n(), op, "u");
  check_state(input, n(), op, "input");
  // The input may broadcast over networks but must not add networks the state lacks.
  bool fits = input.dim() <= u.dim();
  for (int64_t d = 1; fits && d <= input.dim(); ++d)
    fits = input.size(-d) == 1 || input.size(-d) == u.size(-d);
  GCQ_CHECK(fits, op, "input " << shape_str(input.sizes()) << " does not broadcast to the state " << shape_str(u.sizes()));
  return u + (config_.dt / config_.tau) * (-u + recurrent(rate(u)) + input);
}

torch::Tensor Cann::axis_profile(const torch::Tensor& centres, double s) const {
  const char* op = "gcq::Cann::axis_profile";
  GCQ_CHECK(centres.defined() && centres.dim() == 1 && centres.scalar_type() == torch::kFloat64, op,
            "expected centres of shape (C,) float64, got "
                << (centres.defined() ? shape_str(centres.sizes()) + " " + dtype_str(centres.scalar_type())
                                      : std::string("an undefined tensor")));
  GCQ_CHECK(positive(s), op, "expected a width s > 0, got s = " << s);
  const auto d = wrap_tensor(angles_.unsqueeze(0) - centres.unsqueeze(1));  // (C, N)
  return torch::exp(-d * d / (2.0 * s * s));
}

torch::Tensor Cann::bump_rate(double theta, double phi) const {
  const auto f64 = torch::TensorOptions().dtype(torch::kFloat64);
  return bumps_at(*this, torch::tensor({theta}, f64), torch::tensor({phi}, f64), bump_amplitude(config_), config_.a)[0];
}

// exp(-d^2 / 4a^2) is the per-axis Gaussian of width sqrt(2) a.
torch::Tensor Cann::bump_u(double theta, double phi) const {
  const auto f64 = torch::TensorOptions().dtype(torch::kFloat64);
  return bumps_at(*this, torch::tensor({theta}, f64), torch::tensor({phi}, f64), bump_u_amplitude(config_),
                  std::sqrt(2.0) * config_.a)[0];
}

// A network with no activity has no centre: both angles are NaN then.
std::pair<double, double> Cann::centre(const torch::Tensor& r) const {
  const char* op = "gcq::Cann::centre";
  check_state(r, n(), op, "r");
  GCQ_CHECK(r.dim() == 2, op, "expected one network (N, N), got " << shape_str(r.sizes()));
  if (!(r.abs().sum().item<double>() > 0)) return {std::nan(""), std::nan("")};
  const auto c = decode_centres(angles_, r.unsqueeze(0))[0];
  return {c[0].item<double>(), c[1].item<double>()};
}

// ---------------------------------------------------------------------------- demonstration

namespace {

// Demo constants that CannDemoOptions does not expose. Input peaks are in units of U0, the
// settled bump's peak of U, so they mean the same thing for any (N, a, J, k).
constexpr double kTransientPeak = 1.0;  // transient input: about as strong as the bump itself
// Moving input: half the bump's peak. The bump trails it by about 3.4 tau x speed (measured at
// N = 16), so speed and strength together set how sharp the firing map is.
constexpr double kTrackPeak = 0.5;
constexpr double kSpeed = 0.1;          // agent speed, arena units (torus radians) per tau
constexpr double kTurn = 0.2;           // heading diffusion, radians per sqrt(tau): long straight runs
constexpr double kArenaPeriods = 3.0;   // arena side, in torus periods (2 pi)
constexpr int64_t kMaxAgents = 128;     // independent agents (networks) walked in one batch
constexpr int64_t kMapBins = 48;        // rate-map bins per arena side
constexpr int64_t kCanvas = 320;        // trajectory image side, pixels

// Many agents cover the arena in few steps, but the batch stays under LibTorch's parallel grain
// so each op runs on one thread: on a busy 2-core machine with 2 OpenMP threads, 128 agents at
// N = 16 (exactly one grain, so parallel) took 89 s, 127 agents 1.5 s (measured).
int64_t walk_agents(int64_t n) {
  return std::clamp<int64_t>((at::internal::GRAIN_SIZE - 1) / (n * n), 1, kMaxAgents);
}

// State (N, N) as an image with theta to the right and phi up, as in trajectory.png, rolled
// (the torus has no edge) so that the neuron nearest (theta, phi) sits in the middle.
torch::Tensor torus_image(const torch::Tensor& t, double theta, double phi) {
  const int64_t n = t.size(0);
  const double h = kTwoPi / static_cast<double>(n);
  const int64_t si = n / 2 - std::lround((theta + M_PI) / h), sj = n / 2 - std::lround((phi + M_PI) / h);
  return t.roll({si, sj}, {0, 1}).t().flip({0}).contiguous();
}

// The arena maps onto the torus through a 60-degree basis: the torus periods are the arena
// vectors 2 pi (1, 0) and 2 pi (1/2, sqrt(3)/2), so a neuron fires on a hexagonal lattice.
// The network's torus is square, so each field is an ellipse (axes in ratio sqrt(3)).
std::pair<double, double> arena_to_torus(double x, double y) {
  const double s3 = std::sqrt(3.0);
  return {wrap_angle(x - y / s3), wrap_angle(2.0 * y / s3)};
}

struct DotColour {
  uint8_t r, g, b;
};

// A dot of size x size pixels, wrapped at the edges as the torus is.
void put_pixel(torch::Tensor& canvas, int64_t y, int64_t x, DotColour c, int64_t size = 2) {
  auto a = canvas.accessor<uint8_t, 3>();
  const int64_t h = canvas.size(0), w = canvas.size(1);
  for (int64_t dy = 0; dy < size; ++dy)
    for (int64_t dx = 0; dx < size; ++dx) {
      const int64_t yy = ((y + dy) % h + h) % h, xx = ((x + dx) % w + w) % w;
      a[yy][xx][0] = c.r;
      a[yy][xx][1] = c.g;
      a[yy][xx][2] = c.b;
    }
}

// Draws a path of torus points as short wrapped segments, theta to the right and phi up.
void draw_torus_path(torch::Tensor& canvas, const std::vector<std::pair<double, double>>& path, DotColour c, int64_t size) {
  const double px = static_cast<double>(canvas.size(1)) / kTwoPi;
  for (size_t i = 0; i + 1 < path.size(); ++i) {
    const double t0 = path[i].first, p0 = path[i].second;
    const double dth = wrap_angle(path[i + 1].first - t0), dph = wrap_angle(path[i + 1].second - p0);
    const int64_t pieces = 1 + static_cast<int64_t>(std::hypot(dth, dph) * px);
    for (int64_t s = 0; s <= pieces; ++s) {
      const double f = static_cast<double>(s) / pieces;
      const double t = t0 + f * dth + M_PI, p = p0 + f * dph + M_PI;  // [0, 2 pi) up to wrapping
      put_pixel(canvas, canvas.size(0) - 1 - static_cast<int64_t>(std::floor(p * px)),
                static_cast<int64_t>(std::floor(t * px)), c, size);
    }
  }
}

std::string fmt(double x, int precision = 4) {
  std::ostringstream os;
  os << std::setprecision(precision) << x;
  return os.str();
}

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// (a) of the demo: the network settling from a noisy transient input, against Eqs. 4 and 5.
struct Settle {
  torch::Tensor input;                   // (N, N) the transient input
  std::pair<double, double> settled;     // the settled bump's centre
  torch::Tensor r_settled, analytic;     // (N, N) settled rate, Eq. 4's bump there
  double analytic_activity;
  std::vector<double> times, activity, max_u, du_norm, centre_theta, centre_phi;
  double peak, in_theta, in_phi, best_theta, best_phi, lattice_off;
  bool nearest_is_argmax;
  double fine_theta, fine_phi, fine_off;
  bool eq5_holds;
  double profile_error, activity_ratio, settle_seconds;
};

// (b) of the demo: bumps driven along agents' walks, and one neuron's firing map.
struct Walk {
  double side;
  int64_t agents, warmup, cell_i, cell_j;
  torch::Tensor rate_map, ideal_map, visited_mask;  // (bins, bins)
  std::vector<std::pair<double, double>> input_path, bump_path;
  double lag_sum, lag_max;
  int64_t lag_count;
  double bump_alive, coverage, map_corr, walk_seconds;
};

// gen and normal are shared with walk_bump, in this order, as one stream of draws.
Settle settle_from_noise(const Cann& cann, const CannDemoOptions& options, std::mt19937_64& gen,
                         std::normal_distribution<double>& normal) {
  const char* op = "gcq::cann_demo";
  const CannConfig& cfg = cann.config();
  const int64_t n = cfg.n;
  const double a_amp = bump_amplitude(cfg), u0 = bump_u_amplitude(cfg);
  const double spacing = kTwoPi / static_cast<double>(n);
  const auto f64 = torch::TensorOptions().dtype(torch::kFloat64);
  const auto angles = cann.angles();
  std::uniform_real_distribution<double> uniform(-M_PI, M_PI);

  // (a) A noisy transient input at a random off-lattice centre, then free dynamics. The noise is
  // drawn once, so I is one fixed pattern and Eq. 5's argmax over <e_c, I> is well defined.
  const auto t_settle = std::chrono::steady_clock::now();
  const double in_theta = uniform(gen), in_phi = uniform(gen);
  const double peak = kTransientPeak * u0;
  std::vector<double> noise_values(static_cast<size_t>(n * n));
  for (auto& v : noise_values) v = normal(gen);
  const auto input = bumps_at(cann, torch::tensor({in_theta}, f64), torch::tensor({in_phi}, f64), peak, cfg.a)[0] +
                     options.noise * peak * torch::tensor(noise_values, f64).reshape({n, n});  // (N, N)
  const auto no_input = torch::zeros({n, n}, f64);

  const int64_t total_steps = options.input_steps + options.settle_steps;
  std::vector<double> times, activity, max_u, du_norm, centre_theta, centre_phi;
  auto u = torch::zeros({n, n}, f64);
  for (int64_t t = 0; t <= total_steps; ++t) {
    const auto r = cann.rate(u);
    const auto c = cann.centre(r);
    times.push_back(static_cast<double>(t) * cfg.dt);
    activity.push_back(r.sum().item<double>());
    max_u.push_back(u.max().item<double>());
    centre_theta.push_back(c.first);
    centre_phi.push_back(c.second);
    if (t == total_steps) break;
    const auto next = cann.step(u, t < options.input_steps ? input : no_input);
    du_norm.push_back((next - u).norm().item<double>() / cfg.dt);  // ||dU/dt||, independent of dt
    u = next;
  }
  const auto r_settled = cann.rate(u);
  const auto settled = cann.centre(r_settled);
  GCQ_CHECK(std::isfinite(settled.first), op,
            "the network settled to the zero state: the transient input (peak " << peak << ") did not form a bump");
  const auto analytic = cann.bump_rate(settled.first, settled.second);
  const double profile_error = (r_settled - analytic).abs().max().item<double>() / a_amp;
  // Total activity, not the peak: an off-lattice bump's peak falls between neurons.
  const double analytic_activity = analytic.sum().item<double>();
  const double activity_ratio = r_settled.sum().item<double>() / analytic_activity;

  // Eq. 5: <e_c, I> for every lattice centre c at once. e_c is separable, so the scores are the
  // axis profiles' correlation with I along each axis: A P I P^T, P (centres, neurons).
  const auto profiles = cann.axis_profile(angles, cfg.a);                              // (N, N)
  const auto scores = a_amp * torch::matmul(torch::matmul(profiles, input), profiles.t());  // (N, N)
  const int64_t best = scores.argmax().item<int64_t>();
  const double best_theta = angles[best / n].item<double>(), best_phi = angles[best % n].item<double>();
  const double off_theta = std::abs(wrap_angle(settled.first - best_theta));
  const double off_phi = std::abs(wrap_angle(settled.second - best_phi));
  const double lattice_off = std::max(off_theta, off_phi);
  const bool nearest_is_argmax = lattice_off < 0.5 * spacing;
  // The same argmax over a codebook 8 times finer per axis, K = (8N)^2, close to the continuum's.
  // The lattice verdict alone fails whenever that argmax lies near a cell boundary. Eq. 5 is
  // template matching to first order in I; measured over 10 seeds at noise 0.5 the settled centre
  // lay a median 0.17 spacings from the fine argmax, the worst 0.88.
  const int64_t fine_n = 8 * n;
  const auto fine_angles = -M_PI + kTwoPi * torch::arange(fine_n, f64) / static_cast<double>(fine_n);
  const auto fine_profiles = cann.axis_profile(fine_angles, cfg.a);  // (8N, N)
  const int64_t fine_best = torch::matmul(torch::matmul(fine_profiles, input), fine_profiles.t()).argmax().item<int64_t>();
  const double fine_theta = fine_angles[fine_best / fine_n].item<double>();
  const double fine_phi = fine_angles[fine_best % fine_n].item<double>();
  const double fine_off = std::max(std::abs(wrap_angle(settled.first - fine_theta)),
                                   std::abs(wrap_angle(settled.second - fine_phi)));
  const bool eq5_holds = fine_off < 0.5 * spacing;
  const double settle_seconds = seconds_since(t_settle);
  return {input, settled, r_settled, analytic, analytic_activity, times, activity, max_u, du_norm, centre_theta,
          centre_phi, peak, in_theta, in_phi, best_theta, best_phi, lattice_off, nearest_is_argmax, fine_theta,
          fine_phi, fine_off, eq5_holds, profile_error, activity_ratio, settle_seconds};
}

Walk walk_bump(const Cann& cann, const CannDemoOptions& options, std::mt19937_64& gen,
               std::normal_distribution<double>& normal) {
  const CannConfig& cfg = cann.config();
  const int64_t n = cfg.n;
  const double a_amp = bump_amplitude(cfg), u0 = bump_u_amplitude(cfg);
  const auto f64 = torch::TensorOptions().dtype(torch::kFloat64);
  const auto angles = cann.angles();

  // (b) The moving bump. Each agent walks smoothly in a square arena, reflecting at its walls; a
  // weaker bump-shaped input sits at the agent's torus position and pulls the network's bump along.
  // One neuron's rate, binned by the agent's arena position, is its firing map.
  const auto t_walk = std::chrono::steady_clock::now();
  const double side = kArenaPeriods * kTwoPi;
  const int64_t agents = walk_agents(n);
  std::uniform_real_distribution<double> in_arena(0.0, side), heading0(-M_PI, M_PI);
  std::vector<double> px(agents), py(agents), heading(agents);
  std::vector<double> tor_theta(agents), tor_phi(agents);
  for (int64_t b = 0; b < agents; ++b) {
    px[b] = in_arena(gen);
    py[b] = in_arena(gen);
    heading[b] = heading0(gen);
    std::tie(tor_theta[b], tor_phi[b]) = arena_to_torus(px[b], py[b]);
  }
  // Start on the analytic bump under each agent so the map has no transient from U = 0.
  auto uw = bumps_at(cann, torch::tensor(tor_theta, f64), torch::tensor(tor_phi, f64), u0,
                     std::sqrt(2.0) * cfg.a);  // (B, N, N)
  const int64_t cell_i = n / 2, cell_j = n / 2;  // the middle neuron, at (0, 0) for even N
  std::vector<double> rate_sum(kMapBins * kMapBins, 0.0), visits(kMapBins * kMapBins, 0.0);
  std::vector<std::pair<double, double>> input_path, bump_path;
  double lag_sum = 0, lag_max = 0;
  int64_t lag_count = 0;
  const int64_t warmup = std::min<int64_t>(options.walk_steps / 10, static_cast<int64_t>(5.0 * cfg.tau / cfg.dt));
  for (int64_t t = 0; t < options.walk_steps; ++t) {
    for (int64_t b = 0; b < agents; ++b) {
      heading[b] += kTurn * std::sqrt(cfg.dt) * normal(gen);
      double x = px[b] + kSpeed * cfg.dt * std::cos(heading[b]);
      double y = py[b] + kSpeed * cfg.dt * std::sin(heading[b]);
      if (x < 0 || x > side) {
        heading[b] = M_PI - heading[b];
        x = std::clamp(x, 0.0, side);
      }
      if (y < 0 || y > side) {
        heading[b] = -heading[b];
        y = std::clamp(y, 0.0, side);
      }
      px[b] = x;
      py[b] = y;
      std::tie(tor_theta[b], tor_phi[b]) = arena_to_torus(x, y);
    }
    const auto drive = bumps_at(cann, torch::tensor(tor_theta, f64), torch::tensor(tor_phi, f64), kTrackPeak * u0,
                                cfg.a);  // (B, N, N)
    uw = cann.step(uw, drive);
    const auto r = cann.rate(uw);                                                   // (B, N, N)
    const auto centres = decode_centres(angles, r).contiguous();                    // (B, 2)
    const auto cell = r.select(-1, cell_j).select(-1, cell_i).contiguous();         // (B,)
    const auto ca = centres.accessor<double, 2>();
    const auto cr = cell.accessor<double, 1>();
    input_path.emplace_back(tor_theta[0], tor_phi[0]);
    bump_path.emplace_back(ca[0][0], ca[0][1]);
    if (t < warmup) continue;
    for (int64_t b = 0; b < agents; ++b) {
      const double lag = torus_distance(ca[b][0] - tor_theta[b], ca[b][1] - tor_phi[b]);
      lag_sum += lag;
      lag_max = std::max(lag_max, lag);
      ++lag_count;
      const int64_t bx = std::min(kMapBins - 1, static_cast<int64_t>(px[b] / side * kMapBins));
      const int64_t by = std::min(kMapBins - 1, static_cast<int64_t>(py[b] / side * kMapBins));
      rate_sum[by * kMapBins + bx] += cr[b];
      visits[by * kMapBins + bx] += 1;
    }
  }
  const double bump_alive = uw.abs().amax({-2, -1}).min().item<double>() / u0;

  // The measured map against the map a perfectly tracking bump would give: the chosen neuron's
  // analytic rate A g(theta_cell - theta(x)) g(phi_cell - phi(x)) at each bin's centre.
  auto rate_map = torch::zeros({kMapBins, kMapBins}, f64);  // rows: y from top (high) to bottom
  auto ideal_map = torch::zeros({kMapBins, kMapBins}, f64);
  auto visited_mask = torch::ones({kMapBins, kMapBins}, torch::kBool);  // true where never visited
  auto vm = visited_mask.accessor<bool, 2>();
  auto rm = rate_map.accessor<double, 2>();
  auto im = ideal_map.accessor<double, 2>();
  const double cell_theta = angles[cell_i].item<double>(), cell_phi = angles[cell_j].item<double>();
  int64_t visited = 0;
  for (int64_t by = 0; by < kMapBins; ++by)
    for (int64_t bx = 0; bx < kMapBins; ++bx) {
      const int64_t row = kMapBins - 1 - by;
      const auto tp = arena_to_torus((bx + 0.5) * side / kMapBins, (by + 0.5) * side / kMapBins);
      const double dth = wrap_angle(cell_theta - tp.first), dph = wrap_angle(cell_phi - tp.second);
      im[row][bx] = a_amp * std::exp(-(dth * dth + dph * dph) / (2.0 * cfg.a * cfg.a));
      const double v = visits[by * kMapBins + bx];
      if (v <= 0) continue;
      vm[row][bx] = false;
      rm[row][bx] = rate_sum[by * kMapBins + bx] / v;
      ++visited;
    }
  const auto seen = visited_mask.logical_not();
  const double map_corr =
      visited > 1 ? torch::corrcoef(torch::stack({rate_map.masked_select(seen), ideal_map.masked_select(seen)}))[0][1]
                        .item<double>()
                  : std::nan("");
  const double coverage = static_cast<double>(visited) / static_cast<double>(kMapBins * kMapBins);
  const double walk_seconds = seconds_since(t_walk);
  return {side, agents, warmup, cell_i, cell_j, rate_map, ideal_map, visited_mask, input_path, bump_path,
          lag_sum, lag_max, lag_count, bump_alive, coverage, map_corr, walk_seconds};
}

// The images, summary.json and the summary text of a demo's two runs.
std::string write_demo(const Cann& cann, const CannDemoOptions& options, const Settle& s, const Walk& w) {
  const CannConfig& cfg = cann.config();
  const int64_t n = cfg.n;
  const double a_amp = bump_amplitude(cfg), u0 = bump_u_amplitude(cfg);
  const double spacing = kTwoPi / static_cast<double>(n);
  const auto angles = cann.angles();
  const auto& [input, settled, r_settled, analytic, analytic_activity, times, activity, max_u, du_norm, centre_theta,
               centre_phi, peak, in_theta, in_phi, best_theta, best_phi, lattice_off, nearest_is_argmax, fine_theta,
               fine_phi, fine_off, eq5_holds, profile_error, activity_ratio, settle_seconds] = s;
  const auto& [side, agents, warmup, cell_i, cell_j, rate_map, ideal_map, visited_mask, input_path, bump_path, lag_sum,
               lag_max, lag_count, bump_alive, coverage, map_corr, walk_seconds] = w;
  const std::string dir = options.out_dir;
  const int64_t zoom = std::max<int64_t>(1, 256 / n);
  save_png(dir + "/bump.png",
           tile({upscale(colormap(torus_image(input, settled.first, settled.second), input.min().item<double>(),
                                  input.max().item<double>()),
                         zoom),
                 upscale(colormap(torus_image(r_settled, settled.first, settled.second), 0.0, a_amp), zoom),
                 upscale(colormap(torus_image(analytic, settled.first, settled.second), 0.0, a_amp), zoom)},
                3, 4));

  std::vector<double> step_times(times.begin(), times.end() - 1);
  PlotSpec dyn;
  dyn.title = "CANN settling: input on for t < " + fmt(options.input_steps * cfg.dt) + " tau";
  dyn.xlabel = "time (tau)";
  dyn.ylabel = "activity";
  dyn.series = {{"total rate sum r", times, activity},
                {"max U", times, max_u},
                {"Eq. 4 sum e", {times.front(), times.back()}, {analytic_activity, analytic_activity}}};
  plot_lines(dir + "/dynamics.png", dyn);
  PlotSpec conv;
  conv.title = "CANN convergence";
  conv.xlabel = "time (tau)";
  conv.ylabel = "||dU/dt||";
  conv.logy = true;
  conv.series = {{"||dU/dt||", step_times, du_norm}};
  plot_lines(dir + "/convergence.png", conv);

  const int64_t map_zoom = std::max<int64_t>(1, 288 / kMapBins);
  const double map_hi = std::max(rate_map.max().item<double>(), 1e-300);
  auto map_rgb = colormap(rate_map, 0.0, map_hi);  // bins the agents never visited are drawn grey
  map_rgb.index_put_({visited_mask}, torch::tensor({128, 128, 128}, torch::kUInt8));
  save_png(dir + "/grid_pattern.png",
           tile({upscale(map_rgb, map_zoom), upscale(colormap(ideal_map, 0.0, a_amp), map_zoom)}, 2, 4));

  auto canvas = torch::full({kCanvas, kCanvas, 3}, 255, torch::kUInt8);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < n; ++j) {
      const double f = kCanvas / kTwoPi;
      put_pixel(canvas, kCanvas - 1 - static_cast<int64_t>((angles[j].item<double>() + M_PI) * f),
                static_cast<int64_t>((angles[i].item<double>() + M_PI) * f), {190, 190, 190});
    }
  draw_torus_path(canvas, bump_path, {30, 70, 200}, 2);
  draw_torus_path(canvas, input_path, {230, 60, 40}, 1);
  save_png(dir + "/trajectory.png", canvas);

  nlohmann::json j;
  j["config"] = {{"n", n},
                 {"tau", cfg.tau},
                 {"a", cfg.a},
                 {"J", cfg.J},
                 {"k", cann_k(cfg)},
                 {"inhibition_ratio", cann_inhibition_ratio(cfg)},
                 {"dt", cfg.dt},
                 {"rho", cann_density(n)},
                 {"A", a_amp},
                 {"U0", u0},
                 {"seed", options.seed}};
  j["settle"] = {{"input_steps", options.input_steps},
                 {"settle_steps", options.settle_steps},
                 {"input_peak", peak},
                 {"noise", options.noise},
                 {"input_centre", {in_theta, in_phi}},
                 {"settled_centre", {settled.first, settled.second}},
                 {"eq5_lattice_argmax", {best_theta, best_phi}},
                 {"eq5_lattice_offset_in_spacings", lattice_off / spacing},
                 {"eq5_nearest_codeword_is_argmax", nearest_is_argmax},
                 {"eq5_fine_argmax", {fine_theta, fine_phi}},
                 {"eq5_fine_offset_in_spacings", fine_off / spacing},
                 {"eq5_holds", eq5_holds},
                 {"input_to_settled_distance", torus_distance(settled.first - in_theta, settled.second - in_phi)},
                 {"profile_max_abs_error_over_A", profile_error},
                 {"activity_over_eq4", activity_ratio},
                 {"final_du_dt_norm", du_norm.back()},
                 {"seconds", settle_seconds},
                 {"time", times},
                 {"activity", activity},
                 {"max_u", max_u},
                 {"du_dt_norm", du_norm},
                 {"centre_theta", centre_theta},
                 {"centre_phi", centre_phi}};
  j["walk"] = {{"agents", agents},
               {"steps", options.walk_steps},
               {"warmup_steps", warmup},
               {"input_peak", kTrackPeak * u0},
               {"speed", kSpeed},
               {"arena_side", side},
               {"basis", "60-degree: torus periods are arena vectors 2pi(1,0) and 2pi(1/2,sqrt(3)/2)"},
               {"neuron", {cell_i, cell_j}},
               {"mean_tracking_error", lag_sum / std::max<int64_t>(lag_count, 1)},
               {"max_tracking_error", lag_max},
               {"min_peak_u_over_U0", bump_alive},
               {"map_bins", kMapBins},
               {"map_coverage", coverage},
               {"map_correlation_with_ideal", map_corr},
               {"seconds", walk_seconds}};
  save_json(dir + "/summary.json", j);

  std::ostringstream os;
  os << "CANN N = " << n << ", a = " << cfg.a << ", J = " << cfg.J << ", k = " << fmt(cann_k(cfg))
     << " (inhibition ratio " << fmt(cann_inhibition_ratio(cfg)) << "), A = " << fmt(a_amp) << ", U0 = " << fmt(u0)
     << "\n";
  os << "settling: input at (" << fmt(in_theta) << ", " << fmt(in_phi) << "), noise " << options.noise
     << " x peak; settled at (" << fmt(settled.first) << ", " << fmt(settled.second) << "), final ||dU/dt|| "
     << fmt(du_norm.back(), 3) << "\n";
  os << "  Eq. 5, K = N^2 codebook: argmax_c <e_c, I> at (" << fmt(best_theta) << ", " << fmt(best_phi)
     << "), settled " << fmt(lattice_off / spacing, 3) << " spacings away: nearest codeword "
     << (nearest_is_argmax ? "is" : "is NOT") << " the argmax\n";
  os << "  Eq. 5, K = (8N)^2 codebook: argmax at (" << fmt(fine_theta) << ", " << fmt(fine_phi) << "), settled "
     << fmt(fine_off / spacing, 3) << " spacings away: " << (eq5_holds ? "holds" : "FAILS")
     << " (tolerance half a spacing)\n";
  os << "  Eq. 4: settled profile max |r - e| / A = " << fmt(profile_error, 3) << ", sum r / sum e = "
     << fmt(activity_ratio, 6) << "  (" << fmt(settle_seconds, 3) << " s)\n";
  os << "moving bump: " << agents << " agents x " << options.walk_steps << " steps, mean tracking error "
     << fmt(lag_sum / std::max<int64_t>(lag_count, 1), 3) << " rad (max " << fmt(lag_max, 3)
     << "), map coverage " << fmt(100 * coverage, 3) << "%, correlation with the ideal hexagonal map "
     << fmt(map_corr, 3) << "  (" << fmt(walk_seconds, 3) << " s)\n";
  os << "wrote bump.png (input | settled r | Eq. 4, rolled to centre the bump), dynamics.png, convergence.png, grid_pattern.png (measured | ideal), "
        "trajectory.png (red input, blue bump), summary.json to "
     << dir;
  return os.str();
}

}  // namespace

std::string cann_demo(const CannDemoOptions& options) {
  const char* op = "gcq::cann_demo";
  GCQ_CHECK(options.input_steps >= 1 && options.settle_steps >= 1 && options.walk_steps >= 1, op,
            "expected input_steps, settle_steps and walk_steps >= 1, got " << options.input_steps << ", "
                                                                           << options.settle_steps << ", "
                                                                           << options.walk_steps);
  GCQ_CHECK(std::isfinite(options.noise) && options.noise >= 0, op, "expected noise >= 0, got " << options.noise);
  GCQ_CHECK(!options.out_dir.empty(), op, "expected an output directory, got an empty out_dir");
  torch::NoGradGuard no_grad;
  const Cann cann(options.cann);
  make_dirs(options.out_dir);
  std::mt19937_64 gen(options.seed);
  std::normal_distribution<double> normal(0.0, 1.0);
  const auto settle = settle_from_noise(cann, options, gen, normal);  // draws first, then the walk
  const auto walk = walk_bump(cann, options, gen, normal);
  return write_demo(cann, options, settle, walk);
}

}  // namespace gcq
