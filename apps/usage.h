// Usage errors of the gcq program in its own voice: one line, `gcq CMD: error: ...`, exit
// status 2 (kUsageError), for every way a command line can be wrong: an unknown command or
// option (with the nearest name, or the commands that take it), a missing value, a missing
// required option, a bad value. CLI11 parses; this file only words what it reports.
// Left out: suggestions for positional values (an experiment's name says its choices itself).
#pragma once
#include <CLI/CLI.hpp>

#include <algorithm>
#include <string>
#include <vector>

namespace gcq_usage {

constexpr int kUsageError = 2;

// Thrown by a command for a bad value given on its command line (caught in main: exit 2).
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// Edit distance (insertions, deletions, substitutions, and swaps of two neighbours).
inline size_t edit_distance(const std::string& a, const std::string& b) {
  std::vector<std::vector<size_t>> d(a.size() + 1, std::vector<size_t>(b.size() + 1));
  for (size_t i = 0; i <= a.size(); ++i) d[i][0] = i;
  for (size_t j = 0; j <= b.size(); ++j) d[0][j] = j;
  for (size_t i = 1; i <= a.size(); ++i)
    for (size_t j = 1; j <= b.size(); ++j) {
      d[i][j] = std::min({d[i - 1][j] + 1, d[i][j - 1] + 1, d[i - 1][j - 1] + (a[i - 1] != b[j - 1])});
      if (i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1]) d[i][j] = std::min(d[i][j], d[i - 2][j - 2] + 1);
    }
  return d[a.size()][b.size()];
}

// The closest of `names` to `given`, or "" when none is close (a third of the name's length,
// at least 2 edits).
inline std::string nearest(const std::string& given, const std::vector<std::string>& names) {
  std::string best;
  size_t best_d = std::max<size_t>(2, given.size() / 3) + 1;
  for (const auto& n : names) {
    const size_t d = edit_distance(given, n);
    if (d < best_d) best_d = d, best = n;
  }
  return best;
}

// "--name" of every long option of `app` (with_parents: and its parents', which fall through to it).
inline std::vector<std::string> long_options(const CLI::App* app, bool with_parents = true) {
  std::vector<std::string> out;
  for (; app; app = with_parents ? app->get_parent() : nullptr)
    for (const CLI::Option* o : app->get_options())
      for (const auto& n : o->get_lnames()) out.push_back("--" + n);
  return out;
}

// "gcq data inspect": the program is always "gcq", however it was started.
inline std::string full_name(const CLI::App* app) {
  std::string name;
  for (; app; app = app->get_parent())
    name = (app->get_parent() ? app->get_name() : "gcq") + (name.empty() ? "" : " " + name);
  return name;
}

// Every command and subcommand below `app`, depth first.
inline void all_commands(const CLI::App* app, std::vector<const CLI::App*>& out) {
  for (const CLI::App* sub : app->get_subcommands([](const CLI::App*) { return true; })) {
    out.push_back(sub);
    all_commands(sub, out);
  }
}

inline bool takes(const CLI::App* app, const std::string& option) {
  const auto own = long_options(app, false);
  return std::find(own.begin(), own.end(), option) != own.end();
}

// The command a command line names: the deepest subcommand reached by its words, and the
// first word that names no command when a command was expected (`unknown` then says so).
struct Target {
  const CLI::App* app = nullptr;
  std::string unknown;
};

inline Target target_of(const CLI::App& root, const std::vector<std::string>& args) {
  Target t{&root, ""};
  for (const auto& a : args) {
    if (a.empty() || a[0] == '-') continue;
    const auto subs = t.app->get_subcommands([](const CLI::App*) { return true; });
    if (subs.empty()) break;  // a value or a positional of the command reached
    bool found = false;
    for (const CLI::App* s : subs)
      if (s->get_name() == a) t.app = s, found = true;
    if (!found) {
      if (t.app == &root || t.app->get_require_subcommand_min() > 0) t.unknown = a;
      break;
    }
  }
  return t;
}

// The first word of `args` that looks like a long option and that `app` does not take.
inline std::string first_unknown_option(const CLI::App* app, const std::vector<std::string>& args) {
  const auto known = long_options(app);
  for (const auto& a : args) {
    if (a.size() < 3 || a.compare(0, 2, "--") != 0) continue;
    const std::string name = a.substr(0, a.find('='));
    if (std::find(known.begin(), known.end(), name) == known.end()) return name;
  }
  return "";
}

// One line for a CLI11 parse error of the command line `args` (argv without the program).
inline std::string usage_line(const CLI::App& root, const std::vector<std::string>& args, const CLI::ParseError& e) {
  const Target t = target_of(root, args);
  const std::string who = full_name(t.app);
  if (!t.unknown.empty()) {
    std::vector<std::string> names;
    for (const CLI::App* s : t.app->get_subcommands([](const CLI::App*) { return true; })) names.push_back(s->get_name());
    const std::string near = nearest(t.unknown, names);
    std::string list;
    for (const auto& n : names) list += (list.empty() ? "" : ", ") + n;
    return who + ": error: unknown command '" + t.unknown + "'" + (near.empty() ? "" : " (did you mean '" + near + "'?)") +
           "; commands: " + list;
  }
  const std::string option = first_unknown_option(t.app, args);
  if (!option.empty()) {
    std::vector<const CLI::App*> every;
    all_commands(&root, every);
    std::string others;
    for (const CLI::App* c : every)
      if (c != t.app && takes(c, option)) others += (others.empty() ? "" : ", ") + full_name(c);
    if (!others.empty()) return who + ": error: " + option + " is not an option of " + who + " (taken by " + others + ")";
    const std::string near = nearest(option, long_options(t.app));
    return who + ": error: unknown option " + option + (near.empty() ? "" : " (did you mean " + near + "?)") +
           "; see " + who + " --help";
  }
  std::string what = e.what();
  // CLI11: "--train.steps: 1 required VALUE missing" -> the option needs a value.
  const auto missing = what.find(" required ");
  if (e.get_name() == "ArgumentMismatch" && what.compare(0, 2, "--") == 0 && missing != std::string::npos)
    return who + ": error: option " + what.substr(0, what.find(':')) + " needs a value";
  for (const std::string p : {"The following argument was not expected: ", "The following arguments were not expected: "})
    if (what.compare(0, p.size(), p) == 0)
      return who + ": error: unexpected argument '" + what.substr(p.size()) + "'; see " + who + " --help";
  if (!what.empty()) what[0] = static_cast<char>(std::tolower(static_cast<unsigned char>(what[0])));
  return who + ": error: " + what;
}

}  // namespace gcq_usage
