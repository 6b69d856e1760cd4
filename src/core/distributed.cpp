// The c10d process group behind gcq::dist: rendezvous through a TCPStore (hosted by rank 0,
// or by torchrun's agent), Gloo for the collectives, gradients summed in flat buckets.
#include "gcq/core/distributed.h"

#include <torch/csrc/distributed/c10d/PrefixStore.hpp>
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>

#include <atomic>
#include <chrono>
#include <sstream>

#include "gcq/core/common.h"

namespace gcq::dist {

namespace {

struct Group {
  c10::intrusive_ptr<c10d::ProcessGroupGloo> pg;
  int rank = 0, world = 1;
};

Group& group() {
  static Group g;
  return g;
}

std::atomic<int> g_local{0};

int int_variable(const std::function<const char*(const char*)>& get, const char* name, int fallback, int lo, int hi) {
  const char* v = get(name);
  if (!v || !*v) return fallback;
  char* end = nullptr;
  const long x = std::strtol(v, &end, 10);
  GCQ_CHECK(*end == '\0' && x >= lo && x <= hi, "gcq::dist",
            "environment variable " << name << " = '" << v << "': expected an integer in [" << lo << ", " << hi << "]");
  return static_cast<int>(x);
}

void wait_all(std::vector<c10::intrusive_ptr<c10d::Work>>& works) {
  for (auto& w : works) {
    try {
      w->wait();
    } catch (const std::exception& e) {
      fail("gcq::dist", std::string("a collective with the other ranks failed (a rank ended or the network dropped): ") +
                            first_line(e.what(), 300));
    }
  }
}

struct AllSum : torch::autograd::Function<AllSum> {
  static torch::Tensor forward(torch::autograd::AutogradContext*, const torch::Tensor& x) {
    auto y = x.detach().clone().contiguous();
    all_reduce_sum({y});
    return y;
  }
  static torch::autograd::tensor_list backward(torch::autograd::AutogradContext*, torch::autograd::tensor_list grads) {
    auto g = grads[0].clone().contiguous();
    all_reduce_sum({g});
    return {g};
  }
};

}  // namespace

LaunchEnvironment launch_environment(const std::function<const char*(const char*)>& get) {
  LaunchEnvironment env;
  env.world = int_variable(get, "WORLD_SIZE", 1, 1, 1 << 20);
  env.rank = int_variable(get, "RANK", 0, 0, env.world - 1);
  env.local_rank = int_variable(get, "LOCAL_RANK", env.rank, 0, env.world - 1);
  env.restarts = int_variable(get, "TORCHELASTIC_RESTART_COUNT", 0, 0, 1 << 20);
  if (env.world > 1) {
    const char* addr = get("MASTER_ADDR");
    GCQ_CHECK(addr && *addr, "gcq::dist",
              "WORLD_SIZE = " << env.world << " but MASTER_ADDR is not set (launch with torchrun, or set MASTER_ADDR and "
                              "MASTER_PORT to rank 0's host and a free port)");
    env.addr = addr;
    GCQ_CHECK(get("MASTER_PORT") && *get("MASTER_PORT"), "gcq::dist",
              "WORLD_SIZE = " << env.world << " but MASTER_PORT is not set");
    env.port = int_variable(get, "MASTER_PORT", 0, 1, 65535);
    const char* agent = get("TORCHELASTIC_USE_AGENT_STORE");
    env.agent_store = agent && std::string(agent) == "True";
  }
  return env;
}

bool init_from_environment(double timeout_seconds) {
  auto& g = group();
  if (g.pg) return true;
  const auto env = launch_environment();
  if (env.world <= 1) return false;
  const auto timeout = std::chrono::milliseconds(static_cast<int64_t>(timeout_seconds * 1000));
  c10d::TCPStoreOptions so;
  so.port = static_cast<uint16_t>(env.port);
  so.isServer = env.rank == 0 && !env.agent_store;
  so.numWorkers = env.world;
  so.waitWorkers = false;
  so.timeout = timeout;
  try {
    auto tcp = c10::make_intrusive<c10d::TCPStore>(env.addr, so);
    // torchrun's agent keeps its store over restarts of the group: a restarted group's keys
    // go under their own prefix (as PyTorch's own rendezvous does), or the ranks would read
    // the dead group's addresses.
    auto store = c10::make_intrusive<c10d::PrefixStore>("gcq/attempt_" + std::to_string(env.restarts), tcp);
    auto options = c10d::ProcessGroupGloo::Options::create(timeout);
    if (const char* ifname = std::getenv("GLOO_SOCKET_IFNAME"); ifname && *ifname) {
      std::stringstream names(ifname);
      std::string name;
      while (std::getline(names, name, ',')) options->devices.push_back(c10d::ProcessGroupGloo::createDeviceForInterface(name));
    } else {
      options->devices.push_back(c10d::ProcessGroupGloo::createDefaultDevice());
    }
    g.pg = c10::make_intrusive<c10d::ProcessGroupGloo>(store, env.rank, env.world, options);
  } catch (const std::exception& e) {
    fail("gcq::dist", "rank " + std::to_string(env.rank) + " of " + std::to_string(env.world) + " could not join " +
                          env.addr + ":" + std::to_string(env.port) + ": " + first_line(e.what(), 300));
  }
  g.rank = env.rank;
  g.world = env.world;
  return true;
}

bool active() { return static_cast<bool>(group().pg); }
int rank() { return group().rank; }
int world() { return group().world; }

void all_reduce_sum(const std::vector<torch::Tensor>& tensors, int64_t bucket_bytes) {
  auto& g = group();
  if (!g.pg || tensors.empty()) return;
  // Gloo reduces CPU memory: tensors on a GPU go through CPU copies and back.
  if (std::any_of(tensors.begin(), tensors.end(), [](const torch::Tensor& t) { return !t.device().is_cpu(); })) {
    std::vector<torch::Tensor> host;
    for (const auto& t : tensors) host.push_back(t.cpu());
    all_reduce_sum(host, bucket_bytes);
    torch::NoGradGuard no_grad;
    for (size_t i = 0; i < tensors.size(); ++i)
      if (!tensors[i].device().is_cpu()) tensors[i].copy_(host[i]);
    return;
  }
  // Buckets of same-dtype tensors, flattened into one buffer each, all in flight at once.
  std::vector<std::vector<torch::Tensor>> buckets;
  int64_t bytes = bucket_bytes;
  for (const auto& t : tensors) {
    const int64_t b = t.numel() * t.element_size();
    if (buckets.empty() || bytes + b > bucket_bytes || buckets.back().front().scalar_type() != t.scalar_type()) {
      buckets.emplace_back();
      bytes = 0;
    }
    buckets.back().push_back(t);
    bytes += b;
  }
  std::vector<torch::Tensor> flats;
  std::vector<c10::intrusive_ptr<c10d::Work>> works;
  for (auto& bucket : buckets) {
    std::vector<torch::Tensor> parts;
    for (auto& t : bucket) parts.push_back(t.reshape({-1}));
    std::vector<torch::Tensor> flat = {torch::cat(parts)};
    flats.push_back(flat[0]);
    works.push_back(g.pg->allreduce(flat));
  }
  wait_all(works);
  for (size_t i = 0; i < buckets.size(); ++i) {
    int64_t at = 0;
    for (auto& t : buckets[i]) {
      t.copy_(flats[i].narrow(0, at, t.numel()).view(t.sizes()));
      at += t.numel();
    }
  }
}

torch::Tensor all_sum(const torch::Tensor& x) {
  if (!active()) return x;
  return AllSum::apply(x);
}

torch::Tensor all_gather_rows(const torch::Tensor& x) {
  if (!active()) return x;
  GCQ_CHECK(x.dim() >= 1 && x.is_floating_point(), "gcq::dist::all_gather_rows",
            "expected float rows (n, ...), got " << dtype_str(x.scalar_type()) << " " << shape_str(x.sizes()));
  // Each rank writes its rows into its slot of a zero tensor; the sum over ranks is the stack.
  auto sizes = x.sizes().vec();
  const int64_t n = sizes[0];
  sizes[0] = n * world();
  auto all = torch::zeros(sizes, x.options());
  all.narrow(0, n * rank(), n).copy_(x.detach());
  all_reduce_sum({all});
  return all;
}

void average_gradients(const std::vector<torch::Tensor>& params) {
  if (!active()) return;
  std::vector<torch::Tensor> grads;
  for (const auto& p : params)
    if (p.grad().defined()) grads.push_back(p.mutable_grad());  // the graph is the same on every rank
  all_reduce_sum(grads);
  torch::NoGradGuard no_grad;
  for (auto& g : grads) g.div_(world());
}

void barrier() {
  auto& g = group();
  if (!g.pg) return;
  std::vector<c10::intrusive_ptr<c10d::Work>> works = {g.pg->barrier()};
  wait_all(works);
}

bool reduce_statistics() { return active() && g_local.load() == 0; }
LocalStatistics::LocalStatistics() { ++g_local; }
LocalStatistics::~LocalStatistics() { --g_local; }

}  // namespace gcq::dist
