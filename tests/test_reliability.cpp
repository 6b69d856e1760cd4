// Runs that are killed, interrupted, refused the disk or given a bad loss: the gcq program
// is started as a child process and treated as a user's machine would treat it (SIGKILL at
// random moments, SIGINT/SIGTERM, a file-size limit, a folder made read-only, a second
// trainer on the same folder), and the run folder is checked after each.
#include <gtest/gtest.h>

#include <fcntl.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iterator>
#include <random>
#include <thread>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/eval/features.h"
#include "gcq/experiments/experiment.h"
#include "gcq/models/world_model.h"
#include "gcq/train/train.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
namespace fs = std::filesystem;

namespace {

// The tiny maze run of `steps` steps, checkpointing every `checkpoint_every`.
Json reliability_config(int64_t steps, int64_t checkpoint_every) {
  return test::tiny_maze_config({{"train", {{"steps", steps}, {"checkpoint_every", checkpoint_every}}}});
}

// `gcq ARGS --threads 1` (from `program`, the built one by default) as a child process.
class Child : public test::Child {
 public:
  Child(const std::vector<std::string>& args, std::string log, const std::function<void()>& in_child = {},
        const std::string& program = GCQ_CLI_PATH, const std::map<std::string, std::string>& env = {})
      : test::Child(argv_of(args, program), std::move(log), env, in_child) {}

 private:
  static std::vector<std::string> argv_of(const std::vector<std::string>& args, const std::string& program) {
    std::vector<std::string> all = {program};
    all.insert(all.end(), args.begin(), args.end());
    all.push_back("--threads");
    all.push_back("1");
    return all;
  }
};

// Waits until `ready()` or the child ends (false then); polls without sleeping when `busy`.
bool wait_for(Child& child, const std::function<bool()>& ready, bool busy = false, double seconds = 300) {
  const auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  while (std::chrono::steady_clock::now() < end) {
    if (ready()) return true;
    if (child.poll() >= 0) return false;
    if (!busy) std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  ADD_FAILURE() << "timed out waiting on gcq; its output:\n" << child.output();
  return false;
}

bool has_temporary(const std::string& run, const std::string& name) {
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(run, ec))
    if (e.path().filename().string().rfind(name + ".tmp.", 0) == 0) return true;
  return false;
}

// The step of the run's checkpoint, loading all of it into a model built from `cfg` (-1 when
// there is none); a checkpoint that does not load fails the test.
int64_t checkpoint_step(const std::string& run, const Json& cfg) {
  const auto path = run + "/checkpoint.pt";
  if (!fs::exists(path)) return -1;
  auto model = build_world_model(run_config(cfg));
  torch::optim::Adam opt(model->parameters());
  try {
    return load_checkpoint(path, *model, nullptr).step;
  } catch (const std::exception& e) {
    ADD_FAILURE() << path << " does not load: " << e.what();
    return -2;
  }
}

void expect_same_parameters(const std::string& a, const std::string& b, const Json& cfg) {
  auto ma = build_world_model(run_config(cfg)), mb = build_world_model(run_config(cfg));
  load_checkpoint(a + "/checkpoint.pt", *ma, nullptr);
  load_checkpoint(b + "/checkpoint.pt", *mb, nullptr);
  auto pa = ma->named_parameters(), pb = mb->named_parameters();
  ASSERT_EQ(pa.size(), pb.size());
  for (size_t i = 0; i < pa.size(); ++i)
    EXPECT_TRUE(torch::equal(pa[i].value(), pb[i].value())) << pa[i].key() << " differs";
  auto la = MetricsLog(a + "/metrics.jsonl").read(), lb = MetricsLog(b + "/metrics.jsonl").read();
  ASSERT_EQ(la.size(), lb.size());
  for (size_t i = 0; i < la.size(); ++i) EXPECT_EQ(la[i]["loss"], lb[i]["loss"]) << "logged line " << i;
}

std::vector<std::string> train_args(const std::string& run, const std::string& config, bool resume) {
  std::vector<std::string> a = {"train", "--run", run, "--config", config};
  if (resume) a.push_back("--resume");
  return a;
}

}  // namespace

TEST(Reliability, KilledAtRandomMomentsTheRunResumesToTheUninterruptedResult) {
  // SIGKILL at random times, after a random number of steps, and while a checkpoint is being
  // written; after every kill the checkpoint loads and at most one checkpoint interval is
  // lost; the run, resumed after each kill, ends bit-identical to an uninterrupted one.
  const int64_t steps = 60, every = 3;
  const auto cfg = reliability_config(steps, every);
  const auto dir = test::temp_dir("kill");
  const auto config = dir + "/tiny.json", full = dir + "/full", killed = dir + "/killed";
  save_json(config, cfg);
  const auto t0 = std::chrono::steady_clock::now();
  {
    Child c(train_args(full, config, false), dir + "/full.log");
    ASSERT_EQ(c.wait(), 0) << c.output();
  }
  const double whole = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::mt19937 rng(20261217);
  int kills = 0, during_write = 0, finished = 0;
  for (int attempt = 0; attempt < 60 && !finished; ++attempt) {
    const bool resume = fs::exists(killed + "/checkpoint.pt");
    const int64_t from = std::max<int64_t>(checkpoint_step(killed, cfg), 0);
    // Checkpoints written slowly (a slow disk: a 100 ms pause after their first bytes), so
    // that kills land inside the writes; the results do not depend on it.
    Child c(train_args(killed, config, resume), dir + "/killed.log", {}, GCQ_CLI_PATH,
            {{"GCQ_FAILPOINT", "checkpoint.write_delay_ms:100"}});
    bool reached = false;
    if (kills >= 24) {
      reached = false;  // enough kills: let it finish
    } else if (attempt % 3 == 0) {  // at a random moment, start-up included
      const double at = std::uniform_real_distribution<double>(0.0, 0.3 * whole)(rng);
      const auto until = std::chrono::steady_clock::now() + std::chrono::duration<double>(at);
      while (c.poll() < 0 && std::chrono::steady_clock::now() < until)
        std::this_thread::sleep_for(std::chrono::milliseconds(2));
      reached = c.poll() < 0;
    } else if (attempt % 3 == 1) {  // a random number of steps after the checkpoint it resumed
      const int64_t k = std::uniform_int_distribution<int64_t>(1, every + 1)(rng);
      reached = wait_for(c, [&] { return test::logged_steps(killed) >= std::min(steps - 1, from + k); });
    } else {  // while a checkpoint is written
      const auto own = killed + "/checkpoint.pt.tmp." + std::to_string(c.pid());
      reached = wait_for(c, [&] { return fs::exists(own); }, /*busy=*/true);
    }
    if (!reached) {
      const int code = c.wait();
      ASSERT_EQ(code, 0) << c.output();
      finished = 1;
      break;
    }
    c.signal(SIGKILL);
    ASSERT_EQ(c.wait(), 128 + SIGKILL);
    ++kills;
    if (fs::exists(killed + "/checkpoint.pt.tmp." + std::to_string(c.pid()))) ++during_write;  // this child's
    const int64_t saved = checkpoint_step(killed, cfg), logged = test::logged_steps(killed);
    EXPECT_GE(saved, -1);
    EXPECT_LE(logged - std::max<int64_t>(saved, 0), every) << "more than one checkpoint interval lost";
  }
  ASSERT_TRUE(finished) << "the run never finished";
  EXPECT_GE(kills, 20);
  EXPECT_GE(during_write, 1) << "no kill landed during a checkpoint write";
  EXPECT_FALSE(has_temporary(killed, "checkpoint.pt")) << "a resumed run leaves the dead runs' temporaries";
  std::cout << "[ reliability ] " << kills << " kills survived, " << during_write << " during a checkpoint write\n";
  expect_same_parameters(full, killed, cfg);
  fs::remove_all(dir);
}

TEST(Reliability, SigintAndSigtermStopAfterTheStepWithACheckpoint) {
  const auto cfg = reliability_config(100000, 100000);
  const auto dir = test::temp_dir("signal");
  const auto config = dir + "/tiny.json", run = dir + "/run";
  save_json(config, cfg);
  for (int sig : {SIGINT, SIGTERM}) {
    const bool resume = fs::exists(run + "/checkpoint.pt");
    const int64_t before = resume ? checkpoint_step(run, cfg) : 0;
    Child c(train_args(run, config, resume), dir + "/" + signal_name(sig) + ".log");
    ASSERT_TRUE(wait_for(c, [&] { return test::logged_steps(run) >= before + 3; })) << c.output();
    c.signal(sig);
    ASSERT_EQ(c.wait(60), 128 + sig) << c.output();
    const auto out = c.output();
    EXPECT_NE(out.find("stopped by " + signal_name(sig) + " at step"), std::string::npos) << out;
    EXPECT_NE(out.find("--resume continues the run"), std::string::npos) << out;
    const int64_t saved = checkpoint_step(run, cfg);
    EXPECT_GE(saved, before + 3);
    EXPECT_EQ(saved, test::logged_steps(run)) << "the step under way when the signal came is saved";
  }
  fs::remove_all(dir);
}

TEST(Reliability, ASecondTrainerOnTheSameFolderIsRefusedUntilTheFirstEnds) {
  const auto cfg = reliability_config(100000, 2);
  const auto dir = test::temp_dir("lock");
  const auto config = dir + "/tiny.json", run = dir + "/run";
  save_json(config, cfg);
  fs::create_directories(run);
  {
    const RunLock held(run, "test");
    const auto msg = error_of([&] { train_world_model(cfg, run, false); });
    EXPECT_NE(msg.find("is in use by another gcq process (pid " + std::to_string(::getpid()) + ")"), std::string::npos)
        << msg;
  }
  Child first(train_args(run, config, false), dir + "/first.log");
  ASSERT_TRUE(wait_for(first, [&] { return test::logged_steps(run) >= 1; })) << first.output();
  const auto second = test::gcq_cli("train --threads 1 --run " + run + " --config " + config + " --resume");
  EXPECT_EQ(second.code, 1) << second.out;
  EXPECT_NE(second.out.find(run + " is in use by another gcq process (pid " + std::to_string(first.pid()) + ")"),
            std::string::npos)
      << second.out;
  first.signal(SIGKILL);
  first.wait();
  EXPECT_EQ(error_of([&] { const RunLock again(run, "test"); }), "") << "a killed owner releases the lock";
  fs::remove_all(dir);
}

TEST(Reliability, ANonFiniteLossStopsTheRunAndKeepsTheLastGoodCheckpoint) {
  const auto cfg = reliability_config(8, 2);
  const auto dir = test::temp_dir("nan");
  ::setenv("GCQ_FAILPOINT", "train.nan_loss:5", 1);
  const auto msg = error_of([&] { train_world_model(cfg, dir + "/run", false); });
  ::unsetenv("GCQ_FAILPOINT");
  EXPECT_NE(msg.find("step 5: the loss is nan; stopped before the update"), std::string::npos) << msg;
  EXPECT_NE(msg.find("checkpoint.pt keeps step 4"), std::string::npos) << msg;
  EXPECT_EQ(checkpoint_step(dir + "/run", cfg), 4);
  EXPECT_EQ(test::logged_steps(dir + "/run"), 4);
  // From the kept checkpoint the run goes on once the cause is gone.
  train_world_model(cfg, dir + "/run", true);
  EXPECT_EQ(checkpoint_step(dir + "/run", cfg), 8);
  // A two-stage baseline stops the same way.
  auto two = cfg;
  two["model"]["kind"] = "vq-transformer";
  two["baseline"]["tokenizer_steps"] = 4;
  ::setenv("GCQ_FAILPOINT", "train.nan_loss:3", 1);
  const auto msg2 = error_of([&] { train_world_model(two, dir + "/two", false); });
  ::unsetenv("GCQ_FAILPOINT");
  EXPECT_NE(msg2.find("step 3: the loss is nan"), std::string::npos) << msg2;
  EXPECT_NE(msg2.find("checkpoint.pt keeps step 2"), std::string::npos) << msg2;
  fs::remove_all(dir);
}

TEST(Reliability, AFullDiskFailsTheCheckpointWriteAndKeepsTheOldOne) {
  // A file-size limit (ulimit -f) stands for a full disk: writes past it fail with EFBIG.
  const auto cfg = reliability_config(6, 2);
  const auto dir = test::temp_dir("full");
  const auto config = dir + "/tiny.json", run = dir + "/run";
  save_json(config, cfg);
  train_world_model(cfg, run, false, 2);
  const auto size = static_cast<rlim_t>(fs::file_size(run + "/checkpoint.pt"));
  Child c(train_args(run, config, true), dir + "/full.log", [size] {
    const rlimit lim{size / 2, size / 2};
    ::setrlimit(RLIMIT_FSIZE, &lim);
  });
  EXPECT_EQ(c.wait(), 1) << c.output();
  const auto out = c.output();
  EXPECT_NE(out.find(run + "/checkpoint.pt: write failed"), std::string::npos) << out;
  EXPECT_NE(out.find("File too large"), std::string::npos) << out;
  EXPECT_EQ(checkpoint_step(run, cfg), 2) << "the old checkpoint is kept";
  EXPECT_FALSE(has_temporary(run, "checkpoint.pt")) << "the partial file is removed";
  fs::remove_all(dir);
}

TEST(Reliability, ARunFolderMadeReadOnlyIsAClearErrorAndKeepsItsCheckpoint) {
  // Root ignores file modes, so as root the child runs as the unprivileged user 65534, from a
  // copy of the program that user can execute.
  const bool root = ::geteuid() == 0;
  const auto cfg = reliability_config(100000, 2);
  const auto dir = test::temp_dir("readonly");
  const auto config = dir + "/tiny.json", run = dir + "/run", program = dir + "/gcq";
  save_json(config, cfg);
  fs::copy_file(GCQ_CLI_PATH, program);
  fs::create_directories(run);
  const uid_t nobody = 65534;
  if (root) {
    for (const auto& p : {dir, run, config}) ASSERT_EQ(::chown(p.c_str(), nobody, nobody), 0) << p;
    ::chmod(dir.c_str(), 0755);
  }
  auto as_user = [root, nobody] {
    if (root && (::setgid(nobody) != 0 || ::setuid(nobody) != 0)) ::_exit(126);
  };
  {
    Child c(train_args(run, config, false), dir + "/mid.log", as_user, program);
    ASSERT_TRUE(wait_for(c, [&] { return test::logged_steps(run) >= 3 && fs::exists(run + "/checkpoint.pt"); })) << c.output();
    ASSERT_EQ(::chmod(run.c_str(), 0555), 0);
    EXPECT_EQ(c.wait(), 1) << c.output();
    const auto out = c.output();
    EXPECT_NE(out.find(run + "/"), std::string::npos) << out;
    EXPECT_NE(out.find("Permission denied"), std::string::npos) << out;
  }
  const int64_t kept = checkpoint_step(run, cfg);
  EXPECT_GE(kept, 2);
  {
    Child c(train_args(run, config, true), dir + "/start.log", as_user, program);
    EXPECT_EQ(c.wait(), 1) << c.output();
    const auto out = c.output();
    EXPECT_NE(out.find(run + ": cannot write to the run folder (Permission denied)"), std::string::npos) << out;
  }
  EXPECT_EQ(checkpoint_step(run, cfg), kept);
  ::chmod(run.c_str(), 0755);
  fs::remove_all(dir);
}

TEST(Reliability, AKilledExperimentResumesAndReusesItsFinishedRuns) {
  const auto dir = test::temp_dir("experiment");
  GcqNetTrainOptions fo;
  fo.limit = 256;
  fo.epochs = 1;
  train_gcqnet(dir + "/gcqnet.pt", fo);
  auto cfg = experiment_base_config("codes", "quick");
  schema().merge(cfg, reliability_config(6, 2), "test");
  cfg["eval"]["fd_episodes"] = 8;
  cfg["eval"]["fd_horizons"] = {1, 4};
  cfg["eval"]["featnet"] = dir + "/gcqnet.pt";
  const auto config = dir + "/tiny.json", out = dir + "/codes";
  save_json(config, cfg);
  const std::vector<std::string> args = {"experiment", "codes", "--out", out, "--config", config};
  fs::file_time_type stamp;
  {
    Child c(args, dir + "/first.log");
    ASSERT_TRUE(wait_for(c, [&] {
      return test::logged_steps(out + "/fixed") == 6 && fs::exists(out + "/learnable-codes/config.json");
    })) << c.output();
    c.signal(SIGKILL);
    c.wait();
    stamp = fs::last_write_time(out + "/fixed/checkpoint.pt");
  }
  Child again(args, dir + "/again.log");
  ASSERT_EQ(again.wait(), 0) << again.output();
  const auto log = again.output();
  EXPECT_NE(log.find("resuming " + out + "/fixed"), std::string::npos) << log;
  EXPECT_EQ(fs::last_write_time(out + "/fixed/checkpoint.pt"), stamp) << "the finished run was trained again";
  EXPECT_TRUE(fs::exists(out + "/results.md"));
  fs::remove_all(dir);
}
