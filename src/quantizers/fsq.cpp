// FSQ: bounded, rounded dimensions with the straight-through estimator.
#include "gcq/quantizers/fsq.h"

#include <sstream>

#include "gcq/core/common.h"

namespace gcq {

std::vector<int64_t> parse_levels(const std::string& text, const std::string& option) {
  std::vector<int64_t> levels;
  std::stringstream ss(text);
  for (std::string item; std::getline(ss, item, ',');) {
    size_t used = 0;
    int64_t v = 0;
    try {
      v = std::stoll(item, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    GCQ_CHECK(used == item.size() && !item.empty() && v >= 2 && v <= 65536, option,
              "expected comma-separated integers in [2, 65536], got '" << text << "'");
    levels.push_back(v);
  }
  GCQ_CHECK(!levels.empty(), option, "expected comma-separated integers in [2, 65536], got '" << text << "'");
  return levels;
}

FiniteScalarQuantizer::FiniteScalarQuantizer(int64_t dim, const FsqOptions& o) : dim_(dim) {
  levels_ = parse_levels(o.levels, "fsq.levels");
  const char* op = "gcq::FiniteScalarQuantizer";
  GCQ_CHECK(dim >= 1, op, "expected D >= 1, got " << dim);
  const int64_t d = static_cast<int64_t>(levels_.size());
  std::vector<double> half, offset, shift;
  std::vector<int64_t> basis;
  for (int64_t L : levels_) {
    GCQ_CHECK(size_ <= (int64_t{1} << 40) / L, op, "fsq.levels '" << o.levels << "' make more than 2^40 codes");
    basis.push_back(size_);
    size_ *= L;
    const double h = (L - 1) * (1 - 1e-3) / 2, off = L % 2 == 0 ? 0.5 : 0.0;
    half.push_back(h);
    offset.push_back(off);
    // The shift puts z = 0 on a level. With two levels there is none at the centre (atanh of
    // off / h > 1 is undefined): z = 0 then sits on the boundary between them.
    shift.push_back(off < h ? std::atanh(off / h) : 0.0);
  }
  half_ = register_buffer("half", torch::tensor(half, torch::kFloat32));
  offset_ = register_buffer("offset", torch::tensor(offset, torch::kFloat32));
  shift_ = register_buffer("shift", torch::tensor(shift, torch::kFloat32));
  basis_ = register_buffer("basis", torch::tensor(basis, torch::kInt64));
  if (dim != d) {
    in_ = register_module("project_in", Linear(dim, d));
    out_ = register_module("project_out", Linear(d, dim));
  }
}

torch::Tensor FiniteScalarQuantizer::bound(const torch::Tensor& latents) {
  auto z = in_ ? in_->forward(latents) : latents;
  return torch::tanh(z + shift_) * half_ - offset_;
}

torch::Tensor FiniteScalarQuantizer::unbound(const torch::Tensor& levels) {
  auto width = torch::tensor(levels_, torch::kInt64).div(2, "floor").to(levels.dtype()).to(levels.device());
  auto x = levels / width;  // in [-1, 1]
  return out_ ? out_->forward(x) : x;
}

Quantized FiniteScalarQuantizer::quantize(const torch::Tensor& latents, const torch::Tensor&) {
  const char* op = "gcq::FiniteScalarQuantizer";
  GCQ_CHECK(latents.dim() == 4 && latents.size(3) == dim_, op,
            "expected latents (B, T, M, " << dim_ << "), got " << shape_str(latents.sizes()));
  GCQ_CHECK(latents.numel() == 0 || torch::isfinite(latents).all().item<bool>(), op, "the latents hold NaN or Inf");
  const auto b = bound(latents);
  const auto rounded = torch::round(b);
  const auto q = b + (rounded - b).detach();  // straight through the rounding
  Quantized out;
  out.quantized = unbound(q);
  const auto width = torch::tensor(levels_, torch::kInt64).div(2, "floor").to(latents.device());
  out.indices = ((rounded.detach().to(torch::kInt64) + width) * basis_).sum(-1);
  out.commitment = torch::zeros({}, latents.options());
  return out;
}

torch::Tensor FiniteScalarQuantizer::decode(const torch::Tensor& indices) {
  GCQ_CHECK(indices.scalar_type() == torch::kInt64 &&
                (indices.numel() == 0 || (indices.min().item<int64_t>() >= 0 && indices.max().item<int64_t>() < size_)),
            "gcq::FiniteScalarQuantizer::decode", "indices must be int64 in [0, " << size_ << ")");
  const auto L = torch::tensor(levels_, torch::kInt64).to(indices.device());
  const auto digits = indices.unsqueeze(-1).div(basis_, "floor").remainder(L);
  return unbound((digits - L.div(2, "floor")).to(torch::kFloat32));
}

}  // namespace gcq
