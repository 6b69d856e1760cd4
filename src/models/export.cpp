// gcq export: a run's weights and config in files numpy and PyTorch read without gcq.
#include "gcq/models/export.h"

#include <cstring>
#include <filesystem>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/npz.h"
#include "gcq/models/two_stage.h"

namespace gcq {

namespace {

const char* safetensors_dtype(torch::ScalarType t) {
  switch (t) {
    case torch::kFloat32: return "F32";
    case torch::kFloat64: return "F64";
    case torch::kInt64: return "I64";
    case torch::kInt32: return "I32";
    case torch::kInt16: return "I16";
    case torch::kInt8: return "I8";
    case torch::kUInt8: return "U8";
    case torch::kBool: return "BOOL";
    default: return nullptr;
  }
}

torch::Tensor text_array(const std::string& text) {
  auto t = torch::empty({static_cast<int64_t>(text.size())}, torch::kUInt8);
  std::memcpy(t.data_ptr<uint8_t>(), text.data(), text.size());
  return t;
}

}  // namespace

std::vector<std::pair<std::string, torch::Tensor>> export_tensors(torch::nn::Module& module) {
  std::vector<std::pair<std::string, torch::Tensor>> out;
  auto add = [&](const std::string& name, const torch::Tensor& t) {
    auto v = t.detach().to(torch::kCPU);
    if (v.is_floating_point()) v = v.to(torch::kFloat32);
    else if (v.scalar_type() != torch::kBool && v.scalar_type() != torch::kUInt8) v = v.to(torch::kInt64);
    out.emplace_back(name, v.contiguous());
  };
  for (const auto& p : module.named_parameters(/*recurse=*/true)) add(p.key(), p.value());
  for (const auto& b : module.named_buffers(/*recurse=*/true)) add(b.key(), b.value());
  return out;
}

namespace {

Json backbone_json(const BackboneConfig& b) {
  return {{"name", b.name},          {"image", b.image}, {"image_width", b.frame_width()},
          {"channels", b.channels},  {"codes", b.codes},
          {"code_dim", b.code_dim},  {"width", b.width},
          {"depth", b.depth},        {"heads", b.heads},
          {"patch", b.patch},        {"mlp_ratio", b.mlp_ratio},
          {"spatial", b.spatial},    {"shift", b.shift},
          {"base_channels", b.base_channels}, {"stages", b.stages},
          {"res_blocks", b.res_blocks}};
}

}  // namespace

Json export_metadata(WorldModel& model) {
  Json meta = {{"format", kExportFormat}, {"kind", model.name()}};
  if (auto* two = dynamic_cast<TwoStageWorld*>(&model)) {  // the tokenizer's backbone and the code grid
    meta["backbone"] = backbone_json(two->tokenizer()->encoder()->config());
    meta["grid"] = {two->grid_rows(), two->grid_cols()};
    meta["codebook"] = {{"size", two->tokenizer()->quantizer().codebook_size()}, {"dim", two->tokenizer()->quantizer().dim()}};
    return meta;
  }
  GcqWorldModel* g = model.gcq();
  if (!g) return meta;
  meta["backbone"] = backbone_json((*g)->encoder()->config());
  const auto& map = (*g)->quantizer().action_map();
  Json moves = Json::array();
  for (const auto& row : map.moves) {
    Json r = Json::array();
    for (Move m : row) r.push_back(move_name(m));
    moves.push_back(r);
  }
  const auto disp = map.displacements();  // (A, M, 2)
  Json d = Json::array();
  for (int64_t a = 0; a < disp.size(0); ++a) {
    Json per_module = Json::array();
    for (int64_t m = 0; m < disp.size(1); ++m)
      per_module.push_back({disp[a][m][0].item<int64_t>(), disp[a][m][1].item<int64_t>()});
    d.push_back(per_module);
  }
  meta["action_map"] = {{"groups", map.num_groups}, {"module_group", map.module_group}, {"moves", moves},
                        {"step", map.step}, {"displacements", d}};
  const auto& cb = (*g)->quantizer().codebook();
  meta["codebook"] = {{"n", cb.n()}, {"side", cb.side()}, {"size", cb.size()}, {"dim", cb.dim()}};
  return meta;
}

void save_safetensors(const std::string& path, const std::vector<std::pair<std::string, torch::Tensor>>& tensors,
                      const std::vector<std::pair<std::string, std::string>>& metadata) {
  const char* op = "gcq::save_safetensors";
  Json header = Json::object();
  Json meta = Json::object();
  for (const auto& m : metadata) meta[m.first] = m.second;
  if (!metadata.empty()) header["__metadata__"] = meta;
  std::vector<torch::Tensor> data;
  int64_t offset = 0;
  for (const auto& [name, tensor] : tensors) {
    GCQ_CHECK(!name.empty() && name != "__metadata__" && !header.contains(name), op,
              path << ": tensor name '" << name << "' is empty, reserved or given twice");
    auto t = tensor.detach().to(torch::kCPU).contiguous();
    const char* dtype = safetensors_dtype(t.scalar_type());
    GCQ_CHECK(dtype, op, path << ": tensor '" << name << "' has dtype " << dtype_str(t.scalar_type()) << ", which safetensors has no name for here");
    const int64_t bytes = t.numel() * t.element_size();
    header[name] = {{"dtype", dtype}, {"shape", t.sizes().vec()}, {"data_offsets", {offset, offset + bytes}}};
    offset += bytes;
    data.push_back(t);
  }
  std::string text = header.dump();
  while (text.size() % 8 != 0) text += ' ';  // the data starts 8-byte aligned
  atomic_write(path, [&](std::ostream& f) {
    uint64_t n = text.size();
    char len[8];
    for (int i = 0; i < 8; ++i) len[i] = static_cast<char>((n >> (8 * i)) & 0xff);
    f.write(len, 8);
    f.write(text.data(), static_cast<std::streamsize>(text.size()));
    for (const auto& t : data)
      f.write(static_cast<const char*>(t.data_ptr()), static_cast<std::streamsize>(t.numel() * t.element_size()));
  });
}

ExportSummary export_model(WorldModel& model, const Json& config, const std::string& path, const std::string& format) {
  const char* op = "gcq export";
  GCQ_CHECK(format == "npz" || format == "safetensors", op, "--format must be npz or safetensors, got '" << format << "'");
  const auto parent = std::filesystem::path(path).parent_path();
  GCQ_CHECK(parent.empty() || std::filesystem::is_directory(parent), op,
            path << ": cannot write: the folder " << parent.string() << " does not exist");
  auto tensors = export_tensors(model.module());
  ExportSummary s;
  s.path = path;
  s.format = format;
  s.tensors = static_cast<int64_t>(tensors.size());
  for (const auto& t : tensors) s.scalars += t.second.numel();
  const std::string cfg_text = config.dump(), meta_text = export_metadata(model).dump();
  if (format == "npz") {
    tensors.emplace_back("config.json", text_array(cfg_text));
    tensors.emplace_back("export.json", text_array(meta_text));
    save_npz(path, tensors);
  } else {
    save_safetensors(path, tensors, {{"config.json", cfg_text}, {"export.json", meta_text}});
  }
  return s;
}

ExportSummary export_run(const std::string& run_dir, const std::string& out, const std::string& format_in) {
  const char* op = "gcq export";
  GCQ_CHECK(std::filesystem::is_directory(run_dir), op, run_dir << ": no such run folder");
  GCQ_CHECK(format_in == "auto" || format_in == "npz" || format_in == "safetensors", op,
            "--format must be auto, npz or safetensors, got '" << format_in << "'");
  std::string format = format_in;
  if (format == "auto") format = ends_with(out, ".safetensors") ? "safetensors" : "npz";
  const std::string path = out.empty() ? run_dir + "/export." + format : out;
  Json cfg;
  auto model = load_model(run_dir, &cfg, /*fitted_head=*/false, torch::kCPU);
  return export_model(*model, cfg, path, format);
}

}  // namespace gcq
