// The command line's option machinery of the gcq program: ConfigFlags (one flag per config
// option of the sections a command reads, resolved over the defaults, the dataset's own, a
// preset and a config file) and save_options (what a command ran with, next to its outputs).
// Left out: the commands themselves (gcq.cpp) and the wording of usage errors (usage.h).
#pragma once
#include <CLI/CLI.hpp>

#include <algorithm>
#include <map>
#include <string>
#include <vector>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/dataset.h"
#include "gcq/options.h"
#include "usage.h"

namespace gcq_cli {

using gcq::Json;

// Flags shared by the subcommands that take a config: --config, --threads and one flag per
// option of the sections the command reads. A config file may hold the other sections
// only at their defaults: a value the command would ignore is an error.
struct ConfigFlags {
  ConfigFlags(std::string command, std::vector<std::string> sections, std::string why)
      : command(std::move(command)), sections(std::move(sections)), why(std::move(why)) {}
  std::string command;                // "gcq eval"
  std::vector<std::string> sections;  // the sections the command reads
  std::string why;                    // why the others are not read, for the error
  std::string config_file;
  int threads = 0;
  std::map<std::string, std::string> values;
  std::map<std::string, CLI::Option*> flags;

  bool reads(const std::string& key) const {
    const auto section = key.substr(0, key.find('.'));
    return std::find(sections.begin(), sections.end(), section) != sections.end();
  }

  void add_to(CLI::App* sub) {
    sub->add_option("--config", config_file, "JSON config file; its values override the defaults")
        ->check(CLI::ExistingFile);
    sub->add_option("--threads", threads, "CPU threads (default: GCQ_THREADS or all cores)");
    for (const auto& o : gcq::schema().options())
      if (reads(o.key))
        flags[o.key] = sub->add_option("--" + o.key, values[o.key], o.help + " [default: " + o.value.dump() + "]")
                           ->type_name("VALUE")
                           ->group("Config options");
  }

  // The defaults <- the chosen dataset's own <- base (an experiment's preset: where it differs
  // from the defaults) <- config file <- flags.
  Json resolve(Json base = nullptr) const {
    const auto& s = gcq::schema();
    if (base.is_null()) base = s.defaults();
    Json cfg = resolve_over(base);
    const std::string name = cfg["data"]["name"].get<std::string>();
    const Json own = gcq::dataset_defaults(name);
    if (own.empty()) return cfg;
    Json with = s.defaults();
    s.merge(with, own, "the defaults of data.name " + name);
    std::vector<std::pair<std::string, std::string>> preset;
    for (const auto& o : s.options())
      if (gcq::config_at(base, o.key) != o.value) preset.emplace_back(o.key, gcq::config_at(base, o.key).dump());
    s.apply(with, preset, "the experiment's preset");
    return resolve_over(std::move(with));
  }

  Json resolve_over(Json cfg) const {
    const auto& s = gcq::schema();
    if (!config_file.empty()) {
      const Json before = cfg;
      s.merge(cfg, gcq::load_json(config_file), config_file);
      for (const auto& o : s.options())
        GCQ_CHECK(reads(o.key) || gcq::config_at(cfg, o.key) == gcq::config_at(before, o.key), command,
                  config_file << ": " << o.key << " is not read by " << command << " (" << why << "); remove it");
    }
    std::vector<std::pair<std::string, std::string>> given;
    for (const auto& [key, opt] : flags)
      if (opt->count() > 0) given.emplace_back(key, values.at(key));
    try {
      s.apply(cfg, given, "command line");
    } catch (const std::exception& e) {
      throw gcq_usage::UsageError(e.what());  // a bad value on the command line: a usage error
    }
    gcq::setup_threads(threads);
    return cfg;
  }
};

// What a subcommand ran with (its options as given or by default; config flags only when
// given), saved as options.json next to its outputs, as train saves config.json.
void save_options(const CLI::App* sub, const std::string& dir, const Json& extra = Json::object()) {
  Json j = {{"command", "gcq " + sub->get_name()}};
  for (const CLI::Option* o : sub->get_options()) {
    if (o->get_lnames().empty() || o->get_lnames()[0] == "help") continue;
    const std::string name = o->get_lnames()[0];
    const bool config_flag = o->get_group() == "Config options";
    if (config_flag && o->count() == 0) continue;
    if (o->get_items_expected_min() == 0) {  // a flag
      j[name] = o->count() > 0;
      continue;
    }
    const std::string text = o->count() > 0 && !o->results().empty() ? o->results().back() : o->get_default_str();
    if (text.empty() && o->count() == 0) continue;  // no default shown (e.g. --threads: GCQ_THREADS or all cores)
    const Json parsed = Json::parse(text, nullptr, /*allow_exceptions=*/false);
    j[name] = parsed.is_discarded() ? Json(text) : parsed;
  }
  j.update(extra);
  gcq::make_dirs(dir);
  gcq::save_json(dir + "/options.json", j);
}

}  // namespace gcq_cli
