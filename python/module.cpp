// gcq._gcq, the compiled half of the Python package `gcq` (python/gcq/__init__.py is the other):
// the bump codebook, the action maps, the GCQ quantizer with autograd through the C++ fused
// straight-through op, and a trained world model for reconstruction, prediction, planning and
// inverse modeling. Tensors cross as torch.Tensor with no copy: the module links the same
// LibTorch as the PyTorch that imports it. Options arrive as JSON text of config sections, the
// same keys and checks as a config file (docs/config.md).
#include <torch/extension.h>

#include <pybind11/stl.h>

#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "gcq/cann/codebook.h"
#include "gcq/core/common.h"
#include "gcq/data/dataset.h"
#include "gcq/data/environment.h"
#include "gcq/models/model.h"
#include "gcq/options.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/planner.h"
#include "gcq/plan/readers.h"
#include "gcq/quantizers/gcq.h"
#include "module.h"

namespace py = pybind11;
using namespace gcq;

namespace gcq::python_module {

// The defaults with the sections in `text` (a JSON object) merged over them; `source` names
// the caller in errors ("gcq.GCQ").
Json resolved(const std::string& text, const std::string& source) {
  Json overlay;
  try {
    overlay = Json::parse(text);
  } catch (const Json::exception& e) {
    fail(source, std::string("options are not JSON: ") + e.what());
  }
  GCQ_CHECK(overlay.is_object(), source, "options must be an object of config sections, got " << overlay.type_name());
  Json cfg = schema().defaults();
  schema().merge(cfg, overlay, source);
  return cfg;
}

// Python's view of a JSON value (a dict, list, number, ...).
py::object to_python(const Json& j) { return py::module_::import("json").attr("loads")(j.dump()); }

// Integer actions as int64 (Python users hand over int32 or uint8 as often as not); an
// undefined tensor stays undefined.
torch::Tensor as_actions(const torch::Tensor& actions, const std::string& op) {
  if (!actions.defined()) return actions;
  GCQ_CHECK(!actions.is_floating_point() && !actions.is_complex() && actions.scalar_type() != torch::kBool, op,
            "actions must be integer action ids, got " << dtype_str(actions.scalar_type()));
  return actions.to(torch::kInt64);
}

}  // namespace gcq::python_module

using namespace gcq::python_module;

namespace {

// (B, 0) actions for clips of one frame when none are given.
torch::Tensor actions_or_none(const std::optional<torch::Tensor>& actions, const torch::Tensor& latents,
                              const std::string& op) {
  if (actions) return as_actions(*actions, op);
  GCQ_CHECK(latents.dim() >= 2 && latents.size(1) == 1, op,
            "actions are required for sequences (latents " << shape_str(latents.sizes()) << ")");
  return torch::zeros({latents.size(0), 0}, torch::kInt64);
}

py::dict episode_dict(const PlanEpisode& e) {
  py::dict d;
  d["success"] = e.success;
  d["stuck"] = e.stuck;
  d["steps"] = e.steps;
  d["shortest"] = e.shortest;
  d["seconds_per_step"] = e.seconds_per_step;
  d["route"] = e.route;
  return d;
}

PlanOptions plan_options(const std::string& planner, int64_t max_steps, int64_t context, const std::string& goal_read) {
  PlanOptions o;
  o.planner = planner;
  o.max_steps = max_steps;
  o.context = context;
  o.goal_read = goal_read;
  return o;
}

// The GCQ quantizer of a config's cann, codebook, actions and quantizer sections, for M modules.
class PyQuantizer {
 public:
  PyQuantizer(const std::string& options, int64_t modules)
      : PyQuantizer(resolved(options, "gcq.GCQ"), modules) {}

  // (quantized (B, T, M, D), codes (B, T, M), commitment, indices (B, M)); context > 0
  // matches the first `context` frames and shifts the bumps on for the rest.
  py::tuple forward(const torch::Tensor& latents, const std::optional<torch::Tensor>& actions, int64_t context) const {
    const char* op = "gcq.GCQ";
    GCQ_CHECK(latents.defined() && latents.dim() == 4, op,
              "latents must be (B, T, M, D), got " << shape_str(latents.sizes()));
    GCQ_CHECK(latents.size(2) == quantizer_.action_map().num_modules(), op,
              "latents have " << latents.size(2) << " modules (dim 2), the quantizer was built for "
                              << quantizer_.action_map().num_modules());
    const auto a = actions_or_none(actions, latents, op);
    const auto out = context > 0 ? quantizer_.forward_shifts(latents, quantizer_.shifts(a), context)
                                 : quantizer_.forward(latents, a);
    return py::make_tuple(out.quantized, out.codes, out.commitment, out.indices);
  }

  // Per-frame code indices (..., M) -> their codes (..., M, D).
  torch::Tensor decode(const torch::Tensor& codes) const {
    const auto& cb = quantizer_.codebook();
    GCQ_CHECK(!codes.is_floating_point(), "gcq.GCQ.decode", "codes must be integer indices, got " << dtype_str(codes.scalar_type()));
    const auto flat = codes.to(torch::kInt64).reshape({-1});
    GCQ_CHECK(flat.numel() == 0 || (flat.min().item<int64_t>() >= 0 && flat.max().item<int64_t>() < cb.size()),
              "gcq.GCQ.decode", "codes must lie in [0, " << cb.size() << ")");
    auto shape = codes.sizes().vec();
    shape.push_back(cb.dim());
    return cb.codes().index_select(0, flat).view(shape);
  }

  const GcqQuantizer& quantizer() const { return quantizer_; }
  py::object config() const { return to_python(cfg_); }

 private:
  PyQuantizer(Json cfg, int64_t modules)
      : cfg_(std::move(cfg)),
        quantizer_(Codebook(codebook_config(cfg_)), action_map(cfg_, modules), quantizer_options(cfg_)) {}

  Json cfg_;
  GcqQuantizer quantizer_;
};

// A world to act in (the dataset's environment).
struct PyEnvironment {
  std::unique_ptr<Environment> env;
};

// A trained run: any world model; the GCQ ones also plan and invert actions.
class PyWorld {
 public:
  PyWorld(const std::string& run_dir, bool fitted_head, const std::string& device) : run_dir_(run_dir) {
    model_ = load_model(run_dir, &cfg_, fitted_head, parse_device(device, "gcq.load device"));
    rc_ = run_config(cfg_);
    if (model_->gcq()) map_ = std::make_unique<ActionMap>(model_action_map(rc_));
  }

  std::string kind() const { return model_->name(); }
  std::string device() const { return model_->device().str(); }
  std::string label() const { return model_->label(); }
  bool judges_moves() const { return model_->judges_moves(); }
  py::object config() const { return to_python(cfg_); }
  const std::string& run_dir() const { return run_dir_; }

  torch::Tensor reconstruct(const torch::Tensor& frames, const torch::Tensor& actions) {
    torch::NoGradGuard no_grad;
    return model_->reconstruct(frames, as_actions(actions, "gcq.WorldModel.reconstruct"));
  }

  torch::Tensor predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                        const torch::Tensor& future_actions, bool intended) {
    torch::NoGradGuard no_grad;
    const char* op = "gcq.WorldModel.predict";
    const auto ca = as_actions(context_actions, op), fa = as_actions(future_actions, op);
    return intended ? model_->predict_intended(context_frames, ca, fa) : model_->predict(context_frames, ca, fa);
  }

  GcqWorldModel& gcq(const std::string& what) {
    GCQ_CHECK(model_->gcq(), "gcq.WorldModel",
              what << " needs a model with GCQ codes; " << run_dir_ << " holds a '" << model_->name() << "' model");
    return *model_->gcq();
  }
  const ActionMap& map() const { return *map_; }

  // Latents (B, T, M, D) of frames (B, T, C, H, W), as the quantizer matches them.
  torch::Tensor encode(const torch::Tensor& frames) {
    torch::NoGradGuard no_grad;
    return gcq("encode")->encode(frames);
  }
  // The model on a clip: its frames, latents, quantized latents, codes and base indices.
  py::dict forward(const torch::Tensor& frames, const torch::Tensor& actions, int64_t context) {
    WorldModelOutput o;
    {
      py::gil_scoped_release release;
      torch::NoGradGuard no_grad;
      o = gcq("forward")->forward(frames, as_actions(actions, "gcq.WorldModel.forward"), context);
    }
    py::dict d;
    d["frames"] = o.frames;
    d["latents"] = o.latents;
    d["quantized"] = o.quant.quantized;
    d["codes"] = o.quant.codes;
    d["indices"] = o.quant.indices;
    d["commitment"] = o.quant.commitment;
    if (o.actions.defined()) d["actions"] = o.actions;
    return d;
  }
  // The actions (B, T-1), in the model's own ids, that frames (B, T, C, H, W) show (GCQ: the
  // Viterbi search on Eq. 8's scores; LAPO: its inverse model's codes).
  torch::Tensor infer_actions(const torch::Tensor& frames) {
    torch::NoGradGuard no_grad;
    return model_->infer_actions(frames);
  }
  // Frames (B, T, C, H, W) drawn from per-frame codes (B, T, M).
  torch::Tensor decode(const torch::Tensor& codes) {
    torch::NoGradGuard no_grad;
    return gcq("decode")->decode_codes(as_actions(codes, "gcq.WorldModel.decode"));
  }
  // Codes (N, M) of observations (N, H, W, C), each frame on its own.
  torch::Tensor codes(const torch::Tensor& observations) { return frame_codes(gcq("codes"), observations); }
  // The actions (T-1) between neighbouring frames' codes (T, M).
  torch::Tensor inverse(const torch::Tensor& codes) {
    auto& m = gcq("inverse");
    return recover_actions(m->quantizer().codebook(), map(), as_actions(codes, "gcq.WorldModel.inverse"));
  }

  PyEnvironment environment() const {
    const auto dataset = make_dataset(rc_);
    auto env = dataset->environment();
    GCQ_CHECK(env, "gcq.WorldModel.environment",
              "dataset '" << dataset->name() << "' has no environment to act in (its actions are not moves)");
    return PyEnvironment{std::move(env)};
  }

  py::dict plan(PyEnvironment& env, const std::string& planner, int64_t max_steps, int64_t context,
                const std::string& goal_read) {
    auto& m = gcq("planning");
    PlanEpisode e;
    {
      py::gil_scoped_release release;
      e = plan_with_model(m, map(), *env.env, env.env->goal_observation(),
                          plan_options(planner, max_steps, context, goal_read), run_move_judge(m));
    }
    return episode_dict(e);
  }

 private:
  std::string run_dir_;
  Json cfg_;
  RunConfig rc_;
  std::unique_ptr<WorldModel> model_;
  std::unique_ptr<ActionMap> map_;
};

// One planner's decisions, driven from Python: start, then decide / observe until decide
// returns the stay action. It holds the model it reads codes with.
class PyPlanner {
 public:
  PyPlanner(std::shared_ptr<PyWorld> world, const std::string& name, int64_t max_steps, int64_t context,
            const std::string& goal_read)
      : world_(std::move(world)) {
    auto& m = world_->gcq("planning");
    const auto options = plan_options(name, max_steps, context, goal_read);
    const auto& info = find_planner(name);
    const auto judge = run_move_judge(m);
    GCQ_CHECK(!info.needs_judge || judge, "gcq.WorldModel.planner",
              "planner '" << info.name << "' plans with the model's move-validity head; fit it first (gcq validity --run "
                          << world_->run_dir() << ")");
    GCQ_CHECK(context >= 1, "gcq.WorldModel.planner", "context must be >= 1 observations, got " << context);
    const auto& map = world_->map();
    stay_ = stay_action(map.displacements());
    PlanContext ctx{m->quantizer().codebook(), map, model_code_reader(m), model_code_drawer(m),
                    model_sequence_reader(m), options, stay_, judge};
    planner_ = info.make(ctx);
  }

  void start(const torch::Tensor& observation, const torch::Tensor& goal) { planner_->start(observation, goal); }
  int64_t decide() { return planner_->decide(); }
  bool observe(int64_t action, const torch::Tensor& observation) { return planner_->observe(action, observation); }
  int64_t stay() const { return stay_; }

 private:
  std::shared_ptr<PyWorld> world_;
  std::unique_ptr<Planner> planner_;
  int64_t stay_ = 0;
};

std::vector<std::vector<std::string>> move_names(const ActionMap& map) {
  std::vector<std::vector<std::string>> out;
  for (const auto& row : map.moves) {
    out.emplace_back();
    for (auto mv : row) out.back().push_back(move_name(mv));
  }
  return out;
}

}  // namespace

PYBIND11_MODULE(_gcq, m) {
  m.doc() = "gcq's compiled core; use the package `gcq`, which wraps it";

  // gcq's errors are one line naming the operation, what was expected and what arrived; LibTorch's
  // own (c10::Error) arrive without their C++ backtrace.
  static py::exception<Error> error(m, "Error", PyExc_RuntimeError);
  py::register_exception_translator([](std::exception_ptr p) {
    try {
      if (p) std::rethrow_exception(p);
    } catch (const Interrupted& e) {  // gcq.train stopped by Ctrl-C, its checkpoint written
      PyErr_SetString(PyExc_KeyboardInterrupt, e.what());
    } catch (const Error& e) {
      PyErr_SetString(error.ptr(), e.what());
    } catch (const c10::Error& e) {
      PyErr_SetString(error.ptr(), e.what_without_backtrace());
    }
  });

  m.def("defaults", [] { return to_python(schema().defaults()); }, "every option's default, as config sections");
  m.def("resolve", [](const std::string& options) { return to_python(resolved(options, "gcq.config")); },
        py::arg("options"), "the defaults with the sections in `options` (JSON text) merged over them, checked");

  py::class_<Codebook>(m, "Codebook")
      .def(py::init([](const std::string& options) { return Codebook(codebook_config(resolved(options, "gcq.Codebook"))); }),
           py::arg("options"))
      .def_property_readonly("n", &Codebook::n)
      .def_property_readonly("side", &Codebook::side)
      .def_property_readonly("size", &Codebook::size)
      .def_property_readonly("dim", &Codebook::dim)
      .def_property_readonly("codes", &Codebook::codes)
      .def_property_readonly("norms", &Codebook::norms)
      .def_property_readonly("separable", &Codebook::separable)
      .def_property_readonly("translation_invariant", &Codebook::translation_invariant)
      .def("shifted", py::overload_cast<int64_t, int64_t, int64_t>(&Codebook::shifted, py::const_), py::arg("k"),
           py::arg("dt"), py::arg("dp"))
      .def("shifted",
           py::overload_cast<const torch::Tensor&, const torch::Tensor&, const torch::Tensor&>(&Codebook::shifted,
                                                                                              py::const_),
           py::arg("k"), py::arg("dt"), py::arg("dp"))
      .def("offset", &Codebook::offset, py::arg("from_code"), py::arg("to_code"));

  py::class_<ActionMap>(m, "ActionMap")
      .def(py::init([](const std::string& options, int64_t modules) {
             return action_map(resolved(options, "gcq.ActionMap"), modules);
           }),
           py::arg("options"), py::arg("modules"))
      .def_property_readonly("num_groups", [](const ActionMap& a) { return a.num_groups; })
      .def_property_readonly("module_group", [](const ActionMap& a) { return a.module_group; })
      .def_property_readonly("moves", &move_names)
      .def_property_readonly("step", [](const ActionMap& a) { return a.step; })
      .def_property_readonly("num_actions", &ActionMap::num_actions)
      .def_property_readonly("num_modules", &ActionMap::num_modules)
      .def_property_readonly("moving_modules", &ActionMap::moving_modules)
      .def_property_readonly("stay", [](const ActionMap& a) { return stay_action(a.displacements()); })
      .def("displacements", &ActionMap::displacements)
      .def("cumulative_shifts",
           [](const ActionMap& a, const torch::Tensor& actions, int64_t side) {
             return a.cumulative_shifts(as_actions(actions, "gcq.ActionMap.cumulative_shifts"), side);
           },
           py::arg("actions"), py::arg("side"));

  py::class_<PyQuantizer>(m, "Quantizer")
      .def(py::init<const std::string&, int64_t>(), py::arg("options"), py::arg("modules"))
      .def("forward", &PyQuantizer::forward, py::arg("latents"), py::arg("actions") = py::none(),
           py::arg("context") = 0)
      .def("decode", &PyQuantizer::decode, py::arg("codes"))
      .def_property_readonly("codebook", [](const PyQuantizer& q) { return q.quantizer().codebook(); })
      .def_property_readonly("action_map", [](const PyQuantizer& q) { return q.quantizer().action_map(); })
      .def_property_readonly("matcher", [](const PyQuantizer& q) { return q.quantizer().options().matcher; })
      .def_property_readonly("config", &PyQuantizer::config);

  m.def("matchers", [] { return matcher_names(); }, "the matching implementations (quantizer.matcher)");
  m.def("recover_actions",
        [](const Codebook& cb, const ActionMap& map, const torch::Tensor& codes) {
          return recover_actions(cb, map, as_actions(codes, "gcq.recover_actions"));
        },
        py::arg("codebook"), py::arg("action_map"), py::arg("codes"));

  py::class_<PyEnvironment>(m, "Environment")
      .def("reset_world", [](PyEnvironment& e, uint64_t world) { e.env->reset_world(world); }, py::arg("world"))
      .def("reset_pair", [](PyEnvironment& e, bool unseen, int64_t index) { e.env->reset_pair(unseen, index); },
           py::arg("unseen"), py::arg("index"))
      .def_property_readonly("training_worlds", [](const PyEnvironment& e) { return e.env->training_worlds(); })
      .def("observation", [](const PyEnvironment& e) { return e.env->observation(); })
      .def("goal_observation", [](const PyEnvironment& e) { return e.env->goal_observation(); })
      .def("step", [](PyEnvironment& e, int64_t action) { return e.env->step(action); }, py::arg("action"))
      .def_property("agent", [](const PyEnvironment& e) { return e.env->agent(); },
                    [](PyEnvironment& e, const WorldState& s) { e.env->set_agent(s); })
      .def_property("goal", [](const PyEnvironment& e) { return e.env->goal(); },
                    [](PyEnvironment& e, const WorldState& s) { e.env->set_goal(s); })
      .def("distance", [](const PyEnvironment& e) { return e.env->distance(); })
      .def("read_state", [](const PyEnvironment& e, const torch::Tensor& obs) { return e.env->read_state(obs, "gcq.Environment.read_state"); },
           py::arg("observation"))
      .def("describe", [](const PyEnvironment& e) { return e.env->describe(); });

  py::class_<PyPlanner>(m, "Planner")
      .def("start", &PyPlanner::start, py::arg("observation"), py::arg("goal"))
      .def("decide", &PyPlanner::decide)
      .def("observe", &PyPlanner::observe, py::arg("action"), py::arg("observation"))
      .def_property_readonly("stay", &PyPlanner::stay);

  py::class_<PyWorld, std::shared_ptr<PyWorld>>(m, "WorldModel")
      .def(py::init<const std::string&, bool, const std::string&>(), py::arg("run_dir"), py::arg("fitted_head") = true,
           py::arg("device") = "cpu")
      .def_property_readonly("device", &PyWorld::device)
      .def_property_readonly("kind", &PyWorld::kind)
      .def_property_readonly("label", &PyWorld::label)
      .def_property_readonly("judges_moves", &PyWorld::judges_moves)
      .def_property_readonly("config", &PyWorld::config)
      .def_property_readonly("run_dir", &PyWorld::run_dir)
      .def("reconstruct", &PyWorld::reconstruct, py::arg("frames"), py::arg("actions"),
           py::call_guard<py::gil_scoped_release>())
      .def("predict", &PyWorld::predict, py::arg("context_frames"), py::arg("context_actions"),
           py::arg("future_actions"), py::arg("intended") = false, py::call_guard<py::gil_scoped_release>())
      .def("forward", &PyWorld::forward, py::arg("frames"), py::arg("actions"), py::arg("context") = 0)
      .def("encode", &PyWorld::encode, py::arg("frames"), py::call_guard<py::gil_scoped_release>())
      .def("infer_actions", &PyWorld::infer_actions, py::arg("frames"), py::call_guard<py::gil_scoped_release>())
      .def("decode", &PyWorld::decode, py::arg("codes"), py::call_guard<py::gil_scoped_release>())
      .def("codes", &PyWorld::codes, py::arg("observations"), py::call_guard<py::gil_scoped_release>())
      .def("inverse", &PyWorld::inverse, py::arg("codes"))
      .def_property_readonly("codebook",
                             [](PyWorld& w) { return w.gcq("the codebook")->quantizer().codebook(); })
      .def_property_readonly("action_map", [](PyWorld& w) {
        w.gcq("the action map");
        return w.map();
      })
      .def("environment", &PyWorld::environment)
      .def("plan", &PyWorld::plan, py::arg("environment"), py::arg("planner") = "model", py::arg("max_steps") = 200,
           py::arg("context") = 1, py::arg("goal_read") = "frame")
      .def(
          "planner",
          [](std::shared_ptr<PyWorld> w, const std::string& name, int64_t max_steps, int64_t context,
             const std::string& goal_read) { return PyPlanner(std::move(w), name, max_steps, context, goal_read); },
          py::arg("name") = "model", py::arg("max_steps") = 200, py::arg("context") = 1, py::arg("goal_read") = "frame");

  bind_quantizers_and_training(m);
}
