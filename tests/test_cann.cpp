// Tests of the CANN (cann.h): the separable Euler step against a slow loop-based reference,
// the constants' checks, and the dynamics' claims: an off-lattice bump stays put with the
// profile of Eq. 4, a noisy transient input settles to the argmax of Eq. 5, a weak input
// dies out. Left out: timings (bench/) and the codebook built on these bumps.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include "gcq/cann/cann.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "scratch.h"

namespace {

constexpr double kPi = 3.14159265358979323846;

// The obviously correct step: the neurons as a flat list (index i * N + j), r with the global
// sum, and the recurrent input summed over every pair with the wrapped distance on each axis.
// k is recomputed here from the definition rather than taken from gcq::cann_k.
std::vector<double> reference_step(const gcq::CannConfig& c, const std::vector<double>& u,
                                   const std::vector<double>& input) {
  const int64_t n = c.n;
  const double rho = static_cast<double>(n * n) / (4 * kPi * kPi);
  const double k = c.k > 0 ? c.k : c.inhibition * c.J * c.J * rho / (32 * kPi * c.a * c.a);
  double total = 0;
  for (double v : u) total += v * v;
  std::vector<double> r(u.size());
  for (size_t x = 0; x < u.size(); ++x) r[x] = u[x] * u[x] / (1 + k * total);
  auto angle = [&](int64_t i) { return -kPi + 2 * kPi * static_cast<double>(i) / static_cast<double>(n); };
  auto wrapped = [](double d) {
    d = std::fabs(std::fmod(d, 2 * kPi));
    return std::min(d, 2 * kPi - d);
  };
  std::vector<double> out(u.size());
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < n; ++j) {
      double rec = 0;
      for (int64_t i2 = 0; i2 < n; ++i2)
        for (int64_t j2 = 0; j2 < n; ++j2) {
          const double dt = wrapped(angle(i) - angle(i2)), dp = wrapped(angle(j) - angle(j2));
          rec += c.J / (2 * kPi * c.a * c.a) * std::exp(-(dt * dt + dp * dp) / (2 * c.a * c.a)) * r[i2 * n + j2];
        }
      const int64_t x = i * n + j;
      out[x] = u[x] + c.dt / c.tau * (-u[x] + rec + input[x]);
    }
  return out;
}

std::vector<double> to_vector(const torch::Tensor& t) {
  auto c = t.contiguous();
  return std::vector<double>(c.data_ptr<double>(), c.data_ptr<double>() + c.numel());
}

torch::Tensor gaussian_noise(int64_t n, std::mt19937_64& gen, double std) {
  std::normal_distribution<double> normal(0.0, std);
  std::vector<double> v(static_cast<size_t>(n * n));
  for (auto& x : v) x = normal(gen);
  return torch::tensor(v, torch::kFloat64).reshape({n, n});
}

// Runs `on` steps with `input`, then `off` steps without; returns U.
torch::Tensor run(const gcq::Cann& cann, torch::Tensor u, const torch::Tensor& input, int64_t on, int64_t off) {
  const auto none = torch::zeros_like(input);
  for (int64_t t = 0; t < on; ++t) u = cann.step(u, input);
  for (int64_t t = 0; t < off; ++t) u = cann.step(u, none);
  return u;
}

double max_axis_offset(std::pair<double, double> a, std::pair<double, double> b) {
  return std::max(std::abs(gcq::wrap_angle(a.first - b.first)), std::abs(gcq::wrap_angle(a.second - b.second)));
}

gcq::CannConfig config(int64_t n, double inhibition = 0.5) {
  gcq::CannConfig c;
  c.n = n;
  c.inhibition = inhibition;
  return c;
}

}  // namespace

TEST(CannStep, MatchesLoopReference) {
  std::mt19937_64 gen(1);
  std::uniform_real_distribution<double> uniform(-1.0, 1.0);
  std::vector<gcq::CannConfig> configs = {config(5), config(8, 0.9), config(13, 0.2)};
  configs[1].a = 0.7;
  configs[1].J = 2.5;
  configs[2].k = 0.8;  // explicit k instead of the inhibition ratio
  configs[2].dt = 0.2;
  for (const auto& c : configs) {
    const gcq::Cann cann(c);
    const int64_t n = c.n;
    // Two networks in one batch: the inhibition's sum must stay within each network.
    std::vector<double> u_values(static_cast<size_t>(2 * n * n)), in_values(u_values.size());
    for (auto& v : u_values) v = uniform(gen);
    for (auto& v : in_values) v = 0.3 * uniform(gen);
    const auto u = torch::tensor(u_values, torch::kFloat64).reshape({2, n, n});
    const auto input = torch::tensor(in_values, torch::kFloat64).reshape({2, n, n});
    const auto fast = cann.step(u, input);
    for (int64_t b = 0; b < 2; ++b) {
      const auto ref = reference_step(c, to_vector(u[b]), to_vector(input[b]));
      const auto got = to_vector(fast[b]);
      double err = 0, scale = 0;
      for (size_t x = 0; x < ref.size(); ++x) {
        err = std::max(err, std::abs(got[x] - ref[x]));
        scale = std::max(scale, std::abs(ref[x]));
      }
      EXPECT_LT(err, 1e-12 * scale) << "N = " << n << ", network " << b;
    }
  }
}

TEST(CannConfig, RatioAboveOneIsAnErrorNamingTheRatio) {
  auto c = config(16);
  const double rho = gcq::cann_density(16);
  const double k_max = c.J * c.J * rho / (32 * kPi * c.a * c.a);
  c.k = 1.5 * k_max;
  EXPECT_THROW(gcq::bump_amplitude(c), gcq::Error);
  EXPECT_THROW(gcq::validate(c), gcq::Error);
  EXPECT_THROW(gcq::Cann{c}, gcq::Error);
  try {
    gcq::bump_amplitude(c);
    FAIL() << "no error for ratio 1.5";
  } catch (const gcq::Error& e) {
    const std::string msg = e.what();
    EXPECT_EQ(msg.rfind("[gcq::bump_amplitude]", 0), 0u) << msg;
    EXPECT_NE(msg.find("ratio = 1.5"), std::string::npos) << msg;
    EXPECT_NE(msg.find("largest admissible k"), std::string::npos) << msg;
  }
  // The edge of the range is allowed, and there both roots of Eq. 4 meet. The ratio comes out
  // 1 - O(1e-16), whose square root moves A by O(1e-8) relative.
  c.k = k_max;
  const double a_edge = 1.0 / (4 * kPi * c.a * c.a * k_max * rho);
  EXPECT_NEAR(gcq::bump_amplitude(c), a_edge, 1e-6 * a_edge);
  c.k = 0;
  c.inhibition = 1.0;
  EXPECT_NO_THROW(gcq::validate(c));
}

TEST(CannConfig, BadParametersAreErrors) {
  auto expect_error = [](gcq::CannConfig c, const std::string& what) {
    try {
      gcq::validate(c);
      ADD_FAILURE() << "no error for " << what;
    } catch (const gcq::Error& e) {
      EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
    }
  };
  auto c = config(16);
  c.n = 1;
  expect_error(c, "n = 1");
  c = config(16);
  c.tau = 0;
  expect_error(c, "tau = 0");
  c = config(16);
  c.a = -0.5;
  expect_error(c, "a = -0.5");
  c = config(16);
  c.J = 0;
  expect_error(c, "J = 0");
  c = config(16);
  c.dt = 0;
  expect_error(c, "dt = 0");
  c = config(16);
  c.dt = 2.5;
  expect_error(c, "dt < 2 tau");
  expect_error(config(16, 0.0), "inhibition = 0");
  expect_error(config(16, 1.2), "inhibition = 1.2");
}

// Eq. 4's A is a root of the steady state: with U0 = rho J A / 2, the rate's peak
// U0^2 / (1 + k rho 2 pi a^2 U0^2) must give back A. Of the two roots it must be the larger,
// stable one (the smaller is the ignition threshold); the dynamics tests below check stability.
TEST(CannConfig, AmplitudeSolvesTheSteadyState) {
  for (double ratio : {0.1, 0.5, 0.9, 1.0}) {
    const auto c = config(12, ratio);
    const double a_amp = gcq::bump_amplitude(c), u0 = gcq::bump_u_amplitude(c);
    const double rho = gcq::cann_density(c.n), k = gcq::cann_k(c);
    EXPECT_NEAR(u0, rho * c.J * a_amp / 2, 1e-12 * u0);
    EXPECT_NEAR(u0 * u0 / (1 + k * rho * 2 * kPi * c.a * c.a * u0 * u0), a_amp, 1e-10 * a_amp) << "ratio " << ratio;
    EXPECT_GE(a_amp, (1 - 1e-12) / (4 * kPi * c.a * c.a * k * rho)) << "ratio " << ratio;
    EXPECT_NEAR(gcq::cann_inhibition_ratio(c), ratio, 1e-15);
  }
}

TEST(Cann, CentreDecodesOffLatticeBumps) {
  const gcq::Cann cann(config(16));
  for (auto c : std::vector<std::pair<double, double>>{{0.123, -2.5}, {3.1, -3.1}, {-1.0, 0.9}}) {
    const auto got = cann.centre(cann.bump_rate(c.first, c.second));
    EXPECT_LT(max_axis_offset(got, c), 1e-8) << "bump at (" << c.first << ", " << c.second << ")";
  }
  const auto none = cann.centre(torch::zeros({16, 16}, torch::kFloat64));
  EXPECT_TRUE(std::isnan(none.first) && std::isnan(none.second));
}

TEST(Cann, RejectsStatesOfTheWrongShapeOrType) {
  const gcq::Cann cann(config(8));
  const auto u = torch::zeros({8, 8}, torch::kFloat64);
  EXPECT_THROW(cann.step(torch::zeros({8, 7}, torch::kFloat64), u), gcq::Error);
  EXPECT_THROW(cann.step(u, torch::zeros({8, 8}, torch::kFloat32)), gcq::Error);
  EXPECT_THROW(cann.step(u, torch::zeros({3, 8, 8}, torch::kFloat64)), gcq::Error);
  try {
    cann.rate(torch::zeros({4, 9, 9}, torch::kFloat64));
    FAIL() << "no error for a (4, 9, 9) state";
  } catch (const gcq::Error& e) {
    EXPECT_NE(std::string(e.what()).find("(4, 9, 9)"), std::string::npos) << e.what();
  }
}

// The analytic bump at an off-lattice centre is a fixed point of the continuum equations; the
// lattice breaks the translation symmetry slightly (sampled Gaussians of width a / sqrt(2) on
// spacing 2 pi / N, an effect of order exp(-2 pi^2 a^2 / (2 h^2)) ~ 1e-7 at N = 16), so the bump
// creeps. Measured after 100 tau: drift 4.3e-7 rad, profile error 1.0e-6 A at N = 16; 3.5e-6 rad
// and 6.8e-6 A at N = 15. Tolerances 1e-4 rad and 1e-4 A: well above those, far below a neuron
// spacing (0.4 rad) and anything visible.
TEST(Cann, OffLatticeBumpStaysPutWithTheProfileOfEq4) {
  for (int64_t n : {16, 15}) {
    const gcq::Cann cann(config(n));
    const double theta = 0.3711, phi = -2.0537;  // not neuron sites for either N
    const auto u = run(cann, cann.bump_u(theta, phi), torch::zeros({n, n}, torch::kFloat64), 0, 2000);
    const auto r = cann.rate(u);
    const auto c = cann.centre(r);
    const double a_amp = gcq::bump_amplitude(cann.config());
    const double drift = max_axis_offset(c, {theta, phi});
    const double profile = (r - cann.bump_rate(theta, phi)).abs().max().item<double>() / a_amp;
    EXPECT_LT(drift, 1e-4) << "N = " << n;
    EXPECT_LT(profile, 1e-4) << "N = " << n;
    std::printf("[ measured ] N = %ld: drift %.2e rad, max |r - e| / A = %.2e\n", static_cast<long>(n), drift, profile);
  }
}

// Eq. 5: from a transient input I the network settles on argmax_c <e_c, I>. The input is two
// bumps plus noise, on random centres at least 1.5 rad apart; the argmax is found by brute force
// over all N^2 lattice codewords. The settled centre is continuous, so it must lie within half a
// neuron spacing of the winning lattice site on each axis (its nearest codeword is the argmax),
// and the settled state must be one bump of Eq. 4 (winner takes all). Even a perfect match can
// sit up to 0.5 spacings from the lattice site (measured worst here 0.45), so the same claim is
// also checked against a codebook 8 times finer per axis, where the margin is wide (measured
// worst 0.25 spacings, tolerance 0.5). In half the trials the taller input bump is also narrower
// (peak 1 at width a / 2 against peak 0.7 at width a): its inner product is the smaller one, so
// there the prediction differs from "the largest input wins".
TEST(Cann, TransientInputSettlesOnTheInnerProductArgmax) {
  const int64_t n = 16;
  const gcq::Cann cann(config(n));
  const double a = cann.config().a;
  const double u0 = gcq::bump_u_amplitude(cann.config()), a_amp = gcq::bump_amplitude(cann.config());
  const auto angles = cann.angles();
  const double half_spacing = kPi / static_cast<double>(n);
  auto shape = [&](double theta, double phi, double s) {  // unit-peak bump of width s, (N, N)
    const auto f64 = torch::kFloat64;
    return cann.axis_profile(torch::tensor({theta}, f64), s)[0].unsqueeze(1) *
           cann.axis_profile(torch::tensor({phi}, f64), s)[0].unsqueeze(0);
  };
  std::mt19937_64 gen(7);
  std::uniform_real_distribution<double> uniform(-kPi, kPi);
  int won_by_broad = 0;
  double worst = 0, worst_fine = 0;
  const int64_t fine_n = 8 * n;
  const auto fine_angles = -kPi + 2 * kPi * torch::arange(fine_n, torch::kFloat64) / static_cast<double>(fine_n);
  for (int trial = 0; trial < 8; ++trial) {
    const bool narrow = trial % 2 == 1;
    double t1, p1, t2, p2;
    do {
      t1 = uniform(gen), p1 = uniform(gen), t2 = uniform(gen), p2 = uniform(gen);
    } while (std::hypot(gcq::wrap_angle(t1 - t2), gcq::wrap_angle(p1 - p2)) < 1.5);
    const auto input = u0 * (shape(t1, p1, narrow ? a / 2 : a) + 0.7 * shape(t2, p2, a)) +
                       gaussian_noise(n, gen, (narrow ? 0.1 : 0.3) * u0);
    double best = -1e300;
    std::pair<double, double> site;
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; ++j) {
        const double ti = angles[i].item<double>(), pj = angles[j].item<double>();
        const double score = (cann.bump_rate(ti, pj) * input).sum().item<double>();
        if (score > best) best = score, site = {ti, pj};
      }
    // The fine codebook's scores by the separable shortcut (checked against brute force above on
    // the lattice sites, which the fine grid contains).
    const auto fine_p = cann.axis_profile(fine_angles, a);  // (8N, N)
    const auto fine_scores = torch::matmul(torch::matmul(fine_p, input), fine_p.t());
    const int64_t fb = fine_scores.argmax().item<int64_t>();
    const std::pair<double, double> fine_site = {fine_angles[fb / fine_n].item<double>(),
                                                 fine_angles[fb % fine_n].item<double>()};
    const int64_t i_site = std::lround((site.first + kPi) / (2 * kPi) * n) % n;
    const int64_t j_site = std::lround((site.second + kPi) / (2 * kPi) * n) % n;
    EXPECT_NEAR(fine_scores[8 * i_site][8 * j_site].item<double>() * a_amp, best, 1e-9 * std::abs(best));
    if (narrow) won_by_broad += max_axis_offset(site, {t2, p2}) < 0.5;
    const auto r = cann.rate(run(cann, torch::zeros({n, n}, torch::kFloat64), input, 100, 600));
    const auto settled = cann.centre(r);
    worst = std::max(worst, max_axis_offset(settled, site));
    worst_fine = std::max(worst_fine, max_axis_offset(settled, fine_site));
    EXPECT_LT(max_axis_offset(settled, fine_site), half_spacing) << "trial " << trial << " (fine codebook)";
    EXPECT_LT(max_axis_offset(settled, site), half_spacing)
        << "trial " << trial << ": settled at (" << settled.first << ", " << settled.second
        << "), argmax site (" << site.first << ", " << site.second << "), input bumps at (" << t1 << ", " << p1
        << ") and (" << t2 << ", " << p2 << ")";
    const double profile = (r - cann.bump_rate(settled.first, settled.second)).abs().max().item<double>() / a_amp;
    EXPECT_LT(profile, 1e-3) << "trial " << trial;
  }
  EXPECT_EQ(won_by_broad, 4) << "the broad, lower input bump should have the larger inner product every time";
  std::printf("[ measured ] settled centre to argmax site: at most %.2f spacings (lattice), %.2f (fine)\n",
              worst / (2 * half_spacing), worst_fine / (2 * half_spacing));
}

// The zero state is stable: below a threshold (about 0.055 U0 for a 100-step bump-shaped input
// at inhibition 0.5, measured), activity dies out; ten times above it, a bump forms. The strong
// case keeps the weak one from passing by a network that never ignites.
TEST(Cann, WeakInputDecaysToZeroStrongInputIgnites) {
  const int64_t n = 16;
  const gcq::Cann cann(config(n));
  const double u0 = gcq::bump_u_amplitude(cann.config()), a_amp = gcq::bump_amplitude(cann.config());
  const auto shape = cann.bump_rate(1.0, -0.4) / a_amp;  // unit peak
  const auto zero = torch::zeros({n, n}, torch::kFloat64);
  const auto weak = run(cann, zero, 0.02 * u0 * shape, 100, 400);
  EXPECT_LT(weak.abs().max().item<double>(), 1e-6 * u0);
  const auto strong = cann.rate(run(cann, zero, 0.5 * u0 * shape, 100, 400));
  EXPECT_NEAR(strong.sum().item<double>() / cann.bump_rate(1.0, -0.4).sum().item<double>(), 1.0, 1e-3);
  // A small random state with no input also decays.
  std::mt19937_64 gen(3);
  const auto noise = run(cann, gaussian_noise(n, gen, 0.01 * u0), zero, 0, 400);
  EXPECT_LT(noise.abs().max().item<double>(), 1e-6 * u0);
}

// The settled bump's amplitude is Eq. 4's A for any admissible k, not only the default. Near the
// edge (ratio 0.9) the approach slows down; 1000 free steps (50 tau) are enough for all three.
TEST(Cann, SettledAmplitudeIsEq4ForSeveralInhibitions) {
  const int64_t n = 16;
  for (double ratio : {0.2, 0.6, 0.9}) {
    const gcq::Cann cann(config(n, ratio));
    const double u0 = gcq::bump_u_amplitude(cann.config()), a_amp = gcq::bump_amplitude(cann.config());
    const auto input = 0.5 * u0 * cann.bump_rate(-2.2, 0.7) / a_amp;
    const auto r = cann.rate(run(cann, torch::zeros({n, n}, torch::kFloat64), input, 100, 1000));
    const auto c = cann.centre(r);
    const auto e = cann.bump_rate(c.first, c.second);
    const double activity = r.sum().item<double>() / e.sum().item<double>();
    const double profile = (r - e).abs().max().item<double>() / a_amp;
    EXPECT_NEAR(activity, 1.0, 1e-3) << "ratio " << ratio;
    EXPECT_LT(profile, 1e-3) << "ratio " << ratio;
    std::printf("[ measured ] ratio %.1f: A = %.4f, sum r / sum e = %.6f, max |r - e| / A = %.2e\n", ratio, a_amp,
                activity, profile);
  }
}

TEST(CannDemo, WritesImagesAndSummary) {
  if (std::system("command -v gnuplot >/dev/null 2>&1") != 0) GTEST_SKIP() << "gnuplot is not installed";
  gcq::CannDemoOptions o;
  o.out_dir = (gcq::test::scratch_root() / "cann").string();
  o.walk_steps = 200;
  const std::string summary = gcq::cann_demo(o);
  EXPECT_NE(summary.find("Eq. 5"), std::string::npos) << summary;
  for (const char* f : {"bump.png", "dynamics.png", "convergence.png", "grid_pattern.png", "trajectory.png"})
    EXPECT_TRUE(gcq::file_exists(o.out_dir + "/" + f)) << f;
  const auto j = gcq::load_json(o.out_dir + "/summary.json");
  EXPECT_TRUE(j["settle"]["eq5_holds"].get<bool>());
  EXPECT_LT(j["settle"]["profile_max_abs_error_over_A"].get<double>(), 1e-3);
  std::filesystem::remove_all(o.out_dir);
}
