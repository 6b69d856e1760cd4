// gcq::linear: the products on oneDNN (dnnl_sgemm) or BLAS (cblas_sgemm), in one autograd op:
// forward y = x W^T + b; backward dx = dy W, dW = dy^T x, db = sum_rows dy.
#include "gcq/nets/linear.h"

#include <ATen/Parallel.h>

#include <atomic>
#include <cmath>
#include <memory>

#include "gcq/core/common.h"

#include <ATen/autocast_mode.h>

#ifdef GCQ_HAVE_DNNL
#include <oneapi/dnnl/dnnl.hpp>
#endif

extern "C" {
// CBLAS, as libblas.so.3 exports it (row-major 101, no-trans 111, trans 112).
void cblas_sgemm(int order, int transa, int transb, int m, int n, int k, float alpha, const float* a, int lda,
                 const float* b, int ldb, float beta, float* c, int ldc);
}

namespace gcq {

namespace {

// GCQ_GEMM=auto|blas|dnnl in the environment sets the starting backend.
GemmBackend backend_from_env() {
  const char* env = std::getenv("GCQ_GEMM");
  const std::string v = env ? env : "";
  if (v.empty() || v == "auto") return GemmBackend::kAuto;
  if (v == "blas") return GemmBackend::kBlas;
  GCQ_CHECK(v == "dnnl", "GCQ_GEMM", "expected auto, blas or dnnl, got '" << v << "'");
  GCQ_CHECK(have_dnnl(), "GCQ_GEMM", "dnnl: this build has no oneDNN (built without libdnnl-dev)");
  return GemmBackend::kDnnl;
}

// The setting, read from the environment on first use (a bad value throws at every use).
std::atomic<GemmBackend>& backend_setting() {
  static std::atomic<GemmBackend> backend{backend_from_env()};
  return backend;
}
std::atomic<int64_t> g_flops{0};

bool use_dnnl() {
  const GemmBackend backend = backend_setting().load();
  if (!have_dnnl()) return false;
  switch (backend) {
    case GemmBackend::kBlas: return false;
    case GemmBackend::kDnnl: return true;
    // Inside a parallel region oneDNN runs on the calling thread alone, and its small-matrix
    // kernels beat OpenBLAS's there (attention's 68 x 68 x 32 products: 40 against 28 GFLOP/s).
    default: return at::get_num_threads() > 1 || at::in_parallel_region();
  }
}

void blas_sgemm(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, float alpha, const float* a, int64_t lda,
                const float* b, int64_t ldb, float beta, float* c, int64_t ldc) {
  GCQ_CHECK(m <= INT32_MAX && n <= INT32_MAX && k <= INT32_MAX && lda <= INT32_MAX && ldb <= INT32_MAX &&
                ldc <= INT32_MAX,
            "gcq::sgemm", "a product of " << m << " x " << n << " x " << k << " exceeds BLAS's 32-bit sizes");
  cblas_sgemm(101, trans_a ? 112 : 111, trans_b ? 112 : 111, int(m), int(n), int(k), alpha, a, int(lda), b, int(ldb),
              beta, c, int(ldc));
}

#ifdef GCQ_HAVE_DNNL
// sgemm on oneDNN, on the threads OpenMP gives the caller; a failure is an error.
void dnnl_product(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, float alpha, const float* a, int64_t lda,
                  const float* b, int64_t ldb, float beta, float* c, int64_t ldc) {
  const auto status = dnnl_sgemm(trans_a ? 'T' : 'N', trans_b ? 'T' : 'N', m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
  GCQ_CHECK(status == dnnl_success, "gcq::sgemm",
            "oneDNN's sgemm failed (status " << int(status) << ") on " << m << " x " << n << " x " << k);
}

// C (m x n, float32, row stride ldc) = op(A) op(B) (+ C when accumulate), A and B bfloat16,
// products summed in float32: oneDNN's matmul primitive (its primitive cache keeps the
// kernels of shapes seen before).
void bf16_gemm(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, const at::BFloat16* a, int64_t lda,
               const at::BFloat16* b, int64_t ldb, bool accumulate, float* c, int64_t ldc) {
  using dnnl::memory;
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  const memory::desc a_md({m, k}, memory::data_type::bf16, trans_a ? memory::dims{1, lda} : memory::dims{lda, 1});
  const memory::desc b_md({k, n}, memory::data_type::bf16, trans_b ? memory::dims{1, ldb} : memory::dims{ldb, 1});
  const memory::desc c_md({m, n}, memory::data_type::f32, memory::dims{ldc, 1});
  dnnl::primitive_attr attr;
  if (accumulate) {
    dnnl::post_ops ops;
    ops.append_sum(1.0f);
    attr.set_post_ops(ops);
  }
  try {
    const dnnl::matmul::primitive_desc pd(dnnl::matmul::desc(a_md, b_md, c_md), attr, engine);
    memory am(a_md, engine, const_cast<at::BFloat16*>(a)), bm(b_md, engine, const_cast<at::BFloat16*>(b)),
        cm(c_md, engine, c);
    dnnl::stream stream(engine);
    dnnl::matmul(pd).execute(stream, {{DNNL_ARG_SRC, am}, {DNNL_ARG_WEIGHTS, bm}, {DNNL_ARG_DST, cm}});
    stream.wait();
  } catch (const dnnl::error& e) {
    fail("gcq::linear", std::string("oneDNN's bfloat16 product failed on ") + std::to_string(m) + " x " +
                            std::to_string(n) + " x " + std::to_string(k) + ": " + e.what());
  }
}
#endif

// dW (out, in) = dy^T x, a sum over all rows. Blocks of output rows go to LibTorch's threads.
// On oneDNN (unless the backend is BLAS) each block runs as products of 64 rows summed
// pairwise (pairwise_weight_gradient): oneDNN's own sums over thousands of rows are long
// chains, and in an ill-conditioned step (the learned-query and global-readout ViTs of
// tests/test_pyref.py) one product over all rows, or products of 256 rows summed one after
// another, came out 2-5x further from float64 than OpenBLAS and PyTorch; summed pairwise, 64-row
// products are as close as OpenBLAS or closer (Nets.LinearWeightGradientIsAsCloseToFloat64AsBlas),
// and the default ViT step runs 1.13-1.18x faster at 2 threads than with OpenBLAS (here
// OpenBLAS runs older kernels: OPENBLAS_CORETYPE). On BLAS one call a block.
constexpr int64_t kWeightGradientChunk = 64;

#ifdef GCQ_HAVE_DNNL
// dw (n x in, rows contiguous) = g^T x over `rows` rows (g's row stride ldg, x's ldx) on oneDNN:
// products of kWeightGradientChunk rows summed pairwise, as a binary counter (partial l, when
// held, sums 2^l products), so that an entry passes through about log2(rows / 64) roundings
// after its products, not rows / 64.
void pairwise_weight_gradient(const float* g, int64_t ldg, const float* x, int64_t ldx, float* dw, int64_t rows,
                              int64_t in, int64_t n) {
  const int64_t size = n * in, chunks = (rows + kWeightGradientChunk - 1) / kWeightGradientChunk;
  if (chunks <= 1) {
    dnnl_product(true, false, n, in, rows, 1.0f, g, ldg, x, ldx, 0.0f, dw, in);
    return;
  }
  int levels = 1;
  while ((int64_t{1} << levels) < chunks) ++levels;
  // Uninitialised: every partial is written by its product before it is read.
  const std::unique_ptr<float[]> storage(new float[static_cast<size_t>(levels + 1) * size]);
  std::vector<float*> held(levels + 1, nullptr), free_buffers;
  for (int l = 0; l <= levels; ++l) free_buffers.push_back(storage.get() + l * size);
  for (int64_t c = 0; c < chunks; ++c) {
    const int64_t r0 = c * kWeightGradientChunk;
    float* sum = free_buffers.back();
    free_buffers.pop_back();
    dnnl_product(true, false, n, in, std::min(kWeightGradientChunk, rows - r0), 1.0f, g + r0 * ldg, ldg, x + r0 * ldx,
                 ldx, 0.0f, sum, in);
    int l = 0;
    for (; held[l]; ++l) {  // carry: two partials of 2^l products make one of 2^(l+1)
      const float* p = held[l];
      for (int64_t i = 0; i < size; ++i) sum[i] = p[i] + sum[i];
      free_buffers.push_back(held[l]);
      held[l] = nullptr;
    }
    held[l] = sum;
  }
  // What is held, the smallest partials first.
  std::fill(dw, dw + size, 0.0f);
  for (int l = 0; l <= levels; ++l)
    if (held[l])
      for (int64_t i = 0; i < size; ++i) dw[i] += held[l][i];
}
#endif

void weight_gradient(const float* g, const float* x, float* dw, int64_t rows, int64_t in, int64_t out) {
  g_flops.fetch_add(2 * rows * in * out, std::memory_order_relaxed);
  const int64_t threads = at::in_parallel_region() ? 1 : at::get_num_threads();
  const int64_t block = std::max<int64_t>(16, (out + threads - 1) / threads);
  const bool dnnl = have_dnnl() && backend_setting().load() != GemmBackend::kBlas;
  at::parallel_for(0, (out + block - 1) / block, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t o0 = b * block, n = std::min(block, out - o0);
      if (!dnnl) {
        blas_sgemm(true, false, n, in, rows, 1.0f, g + o0, out, x, in, 0.0f, dw + o0 * in, in);
        continue;
      }
#ifdef GCQ_HAVE_DNNL
      pairwise_weight_gradient(g + o0, out, x, in, dw + o0 * in, rows, in, n);
#endif
    }
  });
}

torch::Tensor rows_of(const torch::Tensor& t) { return t.reshape({-1, t.size(-1)}).contiguous(); }

// C (m x n, float32) = op(A) op(B) (+ C when accumulate): A and B float32 (sgemm) or bfloat16
// (bf16_gemm, float32 sums).
void product(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, const torch::Tensor& a, int64_t lda,
             const torch::Tensor& b, int64_t ldb, bool accumulate, float* c, int64_t ldc) {
#ifdef GCQ_HAVE_DNNL
  if (a.scalar_type() == torch::kBFloat16) {
    g_flops.fetch_add(2 * m * n * k, std::memory_order_relaxed);
    bf16_gemm(trans_a, trans_b, m, n, k, a.data_ptr<at::BFloat16>(), lda, b.data_ptr<at::BFloat16>(), ldb, accumulate,
              c, ldc);
    return;
  }
#endif
  sgemm(trans_a, trans_b, m, n, k, 1.0f, a.data_ptr<float>(), lda, b.data_ptr<float>(), ldb, accumulate ? 1.0f : 0.0f,
        c, ldc);
}

// With bf16 (bf16 autocast), x and W are rounded to bfloat16 and the products sum in float32;
// the saved inputs are then the bfloat16 copies (half the memory), and the backward rounds the
// output gradient too.
class LinearFunction : public torch::autograd::Function<LinearFunction> {
 public:
  // Without a bias, b is an empty placeholder (1.13's custom functions take no undefined inputs).
  static torch::Tensor forward(torch::autograd::AutogradContext* ctx, const torch::Tensor& x, const torch::Tensor& w,
                               const torch::Tensor& b, bool has_bias, bool bf16) {
    const auto x2 = bf16 ? rows_of(x).to(torch::kBFloat16) : rows_of(x);
    const auto wc = bf16 ? w.to(torch::kBFloat16).contiguous() : w.contiguous();
    const int64_t rows = x2.size(0), in = wc.size(1), out = wc.size(0);
    // A fresh buffer: with one row, expand(...).contiguous() would be the bias itself, and the
    // product accumulates into y.
    auto y = torch::empty({rows, out}, x.options());
    if (has_bias) y.copy_(b.expand({rows, out}));
    if (rows > 0) product(false, true, rows, out, in, x2, in, wc, in, has_bias, y.data_ptr<float>(), out);
    ctx->save_for_backward({x2, wc});
    ctx->saved_data["has_bias"] = has_bias;
    auto sizes = x.sizes().vec();
    sizes.back() = out;
    return y.view(sizes);
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const auto &x2 = saved[0], &w = saved[1];
    const bool bf16 = x2.scalar_type() == torch::kBFloat16;
    const auto g = rows_of(grads[0]);
    const auto gp = bf16 ? g.to(torch::kBFloat16) : g;  // the products' operand
    const int64_t rows = x2.size(0), in = w.size(1), out = w.size(0);
    torch::Tensor dx, dw, db;
    if (ctx->needs_input_grad(0)) {
      dx = torch::empty({rows, in}, g.options());
      if (rows > 0) product(false, false, rows, in, out, gp, out, w, in, false, dx.data_ptr<float>(), in);
      auto sizes = grads[0].sizes().vec();
      sizes.back() = in;
      dx = dx.view(sizes);
    }
    if (ctx->needs_input_grad(1)) {
      dw = rows > 0 ? torch::empty({out, in}, g.options()) : torch::zeros({out, in}, g.options());
      if (rows > 0 && bf16) product(true, false, out, in, rows, gp, out, x2, in, false, dw.data_ptr<float>(), in);
      else if (rows > 0) weight_gradient(g.data_ptr<float>(), x2.data_ptr<float>(), dw.data_ptr<float>(), rows, in, out);
    }
    if (ctx->saved_data["has_bias"].toBool() && ctx->needs_input_grad(2)) db = g.sum(0);
    return {dx, dw, db, torch::Tensor(), torch::Tensor()};
  }
};

}  // namespace

void set_gemm_backend(GemmBackend backend) {
  GCQ_CHECK(backend != GemmBackend::kDnnl || have_dnnl(), "gcq::set_gemm_backend",
            "this build has no oneDNN (built without libdnnl-dev)");
  backend_setting() = backend;
}

int64_t sgemm_flops() { return g_flops.load(); }
void reset_sgemm_flops() { g_flops = 0; }

bool have_bf16_gemm() {
#ifdef GCQ_HAVE_DNNL
  static const bool native = (dnnl_get_effective_cpu_isa() & dnnl_cpu_isa_avx512_core_bf16) == dnnl_cpu_isa_avx512_core_bf16;
  return native;
#else
  return false;
#endif
}

bool bf16_products() {
  return at::autocast::is_cpu_enabled() && at::autocast::get_autocast_cpu_dtype() == at::kBFloat16 &&
         !c10::impl::tls_is_dispatch_key_excluded(c10::DispatchKey::AutocastCPU) && have_bf16_gemm();
}

bool have_dnnl() {
#ifdef GCQ_HAVE_DNNL
  return true;
#else
  return false;
#endif
}

void sgemm(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, float alpha, const float* a, int64_t lda,
           const float* b, int64_t ldb, float beta, float* c, int64_t ldc) {
  g_flops.fetch_add(2 * m * n * k, std::memory_order_relaxed);
  if (use_dnnl()) {  // never without oneDNN
#ifdef GCQ_HAVE_DNNL
    dnnl_product(trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
    return;
#endif
  }
  blas_sgemm(trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
}

void sgemm_local(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, float alpha, const float* a, int64_t lda,
                 const float* b, int64_t ldb, float beta, float* c, int64_t ldc) {
  g_flops.fetch_add(2 * m * n * k, std::memory_order_relaxed);
#ifdef GCQ_HAVE_DNNL
  dnnl_product(trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
#else
  blas_sgemm(trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
#endif
}

torch::Tensor linear(const torch::Tensor& x, const torch::Tensor& weight, const torch::Tensor& bias) {
  GCQ_CHECK(x.dim() >= 1 && weight.dim() == 2 && x.size(-1) == weight.size(1) &&
                (!bias.defined() || (bias.dim() == 1 && bias.size(0) == weight.size(0))),
            "gcq::linear", "expected x (..., " << weight.size(1) << ") and bias (" << weight.size(0) << "), got x "
                                               << shape_str(x.sizes()) << ", weight " << shape_str(weight.sizes())
                                               << (bias.defined() ? ", bias " + shape_str(bias.sizes()) : std::string()));
  const bool fp32_cpu = x.device().is_cpu() && weight.device().is_cpu() && x.scalar_type() == torch::kFloat32 &&
                        weight.scalar_type() == torch::kFloat32 &&
                        (!bias.defined() || (bias.device().is_cpu() && bias.scalar_type() == torch::kFloat32));
  if (!fp32_cpu || x.dim() == 1) return torch::nn::functional::linear(x, weight, bias);
  return LinearFunction::apply(x, weight, bias.defined() ? bias : torch::empty({0}), bias.defined(), bf16_products());
}

Bf16Autocast::Bf16Autocast(bool on) : on_(on) {
  if (!on_) return;
  was_enabled_ = at::autocast::is_cpu_enabled();
  was_dtype_ = at::autocast::get_autocast_cpu_dtype();
  at::autocast::set_autocast_cpu_dtype(at::kBFloat16);
  at::autocast::set_cpu_enabled(true);
}

Bf16Autocast::~Bf16Autocast() {
  if (!on_) return;
  at::autocast::set_cpu_enabled(was_enabled_);
  at::autocast::set_autocast_cpu_dtype(was_dtype_);
  if (!was_enabled_) at::autocast::clear_cache();
}

LinearImpl::LinearImpl(int64_t in, int64_t out, bool with_bias) : in_features(in), out_features(out) {
  weight = register_parameter("weight", torch::empty({out, in}));
  if (with_bias) bias = register_parameter("bias", torch::empty({out}));
  reset_parameters();
}

void LinearImpl::reset_parameters() {
  // As torch::nn::Linear: weight kaiming-uniform with a = sqrt(5), bias uniform in +-1/sqrt(in).
  torch::NoGradGuard no_grad;
  torch::nn::init::kaiming_uniform_(weight, std::sqrt(5.0));
  if (bias.defined()) {
    const double bound = in_features > 0 ? 1.0 / std::sqrt(double(in_features)) : 0.0;
    torch::nn::init::uniform_(bias, -bound, bound);
  }
}

void LinearImpl::pretty_print(std::ostream& stream) const {
  stream << "gcq::Linear(in_features=" << in_features << ", out_features=" << out_features
         << ", bias=" << (bias.defined() ? "true" : "false") << ")";
}

}  // namespace gcq
