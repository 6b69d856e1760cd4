// The second half of gcq._gcq: any quantizer of the C++ registry (gcq.VQ and gcq.FSQ wrap
// it as torch.nn.Modules whose parameters and buffers are the C++ module's own tensors),
// training a run folder from Python, and a dataset's episodes as tensors.
#include <pybind11/stl.h>

#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/dataset.h"
#include "gcq/options.h"
#include "gcq/quantizers/quantizer.h"
#include "gcq/train/train.h"
#include "module.h"

namespace py = pybind11;

namespace gcq::python_module {

namespace {

// A quantizer of the registry (quantizer_registry(): gcq, vq, fsq) for latents of D numbers,
// built from config sections; GCQ also from the action map of `modules` modules.
class RegistryQuantizer {
 public:
  RegistryQuantizer(const std::string& name, const std::string& options, int64_t dim, int64_t modules) {
    const std::string source = "gcq." + name;
    const RunConfig rc = run_config(resolved(options, source));
    GCQ_CHECK(dim >= 1 && modules >= 1, source, "dim and modules must be >= 1, got " << dim << " and " << modules);
    if (name == "gcq") map_ = std::make_unique<ActionMap>(action_map(rc.json, modules));
    q_ = make_quantizer(name, rc, dim, modules, map_.get());
  }

  // (quantized, indices, commitment, codebook_loss or None) of latents (B, T, M, D).
  py::tuple quantize(const torch::Tensor& latents, const std::optional<torch::Tensor>& actions) {
    const auto a = actions ? as_actions(*actions, "gcq." + q_->name()) : torch::Tensor();
    const auto out = q_->quantize(latents, a);
    return py::make_tuple(out.quantized, out.indices, out.commitment,
                          out.codebook_loss.defined() ? py::cast(out.codebook_loss) : py::none());
  }

  torch::Tensor decode(const torch::Tensor& indices) {
    GCQ_CHECK(!indices.is_floating_point(), "gcq." + q_->name() + ".decode",
              "indices must be integers, got " << dtype_str(indices.scalar_type()));
    return q_->decode(indices.to(torch::kInt64));
  }

  // The C++ module's own tensors, under their names ("embed", "project_in.weight", ...).
  std::vector<std::pair<std::string, torch::Tensor>> parameters() const {
    std::vector<std::pair<std::string, torch::Tensor>> out;
    for (const auto& p : q_->named_parameters()) out.emplace_back(p.key(), p.value());
    return out;
  }
  std::vector<std::pair<std::string, torch::Tensor>> buffers() const {
    std::vector<std::pair<std::string, torch::Tensor>> out;
    for (const auto& b : q_->named_buffers()) out.emplace_back(b.key(), b.value());
    return out;
  }

  void train(bool on) { q_->train(on); }
  bool training() const { return q_->is_training(); }
  std::string name() const { return q_->name(); }
  int64_t codebook_size() const { return q_->codebook_size(); }
  int64_t dim() const { return q_->dim(); }
  double bits_per_clip(int64_t frames, int64_t modules) const { return q_->bits_per_clip(frames, modules); }

 private:
  std::unique_ptr<ActionMap> map_;  // before q_: GCQ keeps a copy, built from it
  std::shared_ptr<Quantizer> q_;
};

// gcq.train: trains (or resumes) the run folder with the config's sections over the defaults.
py::dict train(const std::string& options, const std::string& run_dir, const std::string& resume, int64_t stop_at) {
  const char* op = "gcq.train";
  GCQ_CHECK(resume == "false" || resume == "true" || resume == "auto", op,
            "resume must be False, True or 'auto', got '" << resume << "'");
  GCQ_CHECK(!run_dir.empty(), op, "run_dir is empty: name the run folder");
  GCQ_CHECK(stop_at >= 0, op, "stop_at must be >= 0 (0: train.steps), got " << stop_at);
  const RunConfig rc = run_config(resolved(options, op));
  const bool from_checkpoint = resume == "true" || (resume == "auto" && file_exists(run_dir + "/checkpoint.pt"));
  TrainSummary r;
  {
    py::gil_scoped_release release;  // Ctrl-C stops it at a step's end, the checkpoint written (KeyboardInterrupt)
    r = train_world_model(rc, run_dir, from_checkpoint, stop_at);
  }
  py::dict d;
  d["step"] = r.step;
  d["loss"] = r.loss;
  d["psnr"] = r.psnr;
  d["seconds"] = r.seconds;
  d["already_finished"] = r.already_finished;
  d["resumed"] = from_checkpoint;
  d["run_dir"] = run_dir;
  return d;
}

py::dict episodes_dict(const Episodes& e) {
  py::dict d;
  d["frames"] = e.frames;
  d["actions"] = e.actions;
  d["state"] = e.state.defined() ? py::cast(e.state) : py::none();
  d["intended"] = e.intended.defined() ? py::cast(e.intended) : py::none();
  return d;
}

// A dataset of a config, to read its episodes from Python.
class PyDataset {
 public:
  explicit PyDataset(const std::string& options) : rc_(run_config(resolved(options, "gcq.dataset"))) {
    py::gil_scoped_release release;  // generating a dataset can take a while
    dataset_ = make_dataset(rc_);
  }
  py::dict training() const { return episodes_dict(dataset_->training()); }
  py::dict heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw) const {
    GCQ_CHECK(steps >= 0 && episodes >= 0 && draw >= 0, "gcq.dataset",
              "steps, episodes and draw must be >= 0, got " << steps << ", " << episodes << ", " << draw);
    return episodes_dict(dataset_->heldout(unseen, steps, episodes, draw));
  }
  std::string name() const { return dataset_->name(); }
  std::vector<std::string> action_names() const { return dataset_->action_names(); }
  std::vector<int64_t> frame_shape() const {
    return {dataset_->image(), dataset_->image_width(), dataset_->channels()};
  }
  bool is_static() const { return dataset_->is_static(); }
  py::object config() const { return to_python(rc_.json); }

 private:
  RunConfig rc_;
  std::unique_ptr<Dataset> dataset_;
};

}  // namespace

void bind_quantizers_and_training(py::module_& m) {
  m.def("quantizers", [] { return quantizer_names(); }, "the quantizers of the registry (model.quantizer)");
  py::class_<RegistryQuantizer>(m, "RegistryQuantizer")
      .def(py::init<const std::string&, const std::string&, int64_t, int64_t>(), py::arg("name"), py::arg("options"),
           py::arg("dim"), py::arg("modules") = 1)
      .def("quantize", &RegistryQuantizer::quantize, py::arg("latents"), py::arg("actions") = py::none())
      .def("decode", &RegistryQuantizer::decode, py::arg("indices"))
      .def("parameters", &RegistryQuantizer::parameters)
      .def("buffers", &RegistryQuantizer::buffers)
      .def("train", &RegistryQuantizer::train, py::arg("mode"))
      .def_property_readonly("training", &RegistryQuantizer::training)
      .def_property_readonly("name", &RegistryQuantizer::name)
      .def_property_readonly("codebook_size", &RegistryQuantizer::codebook_size)
      .def_property_readonly("dim", &RegistryQuantizer::dim)
      .def("bits_per_clip", &RegistryQuantizer::bits_per_clip, py::arg("frames"), py::arg("modules"));
  m.def("train", &train, py::arg("options"), py::arg("run_dir"), py::arg("resume"), py::arg("stop_at") = 0,
        "train (or resume) a run folder: options are config sections as JSON text");
  py::class_<PyDataset>(m, "Dataset")
      .def(py::init<const std::string&>(), py::arg("options"))
      .def("training", &PyDataset::training)
      .def("heldout", &PyDataset::heldout, py::arg("unseen"), py::arg("steps") = 0, py::arg("episodes") = 0,
           py::arg("draw") = 0)
      .def_property_readonly("name", &PyDataset::name)
      .def_property_readonly("action_names", &PyDataset::action_names)
      .def_property_readonly("frame_shape", &PyDataset::frame_shape)
      .def_property_readonly("is_static", &PyDataset::is_static)
      .def_property_readonly("config", &PyDataset::config);
}

}  // namespace gcq::python_module
