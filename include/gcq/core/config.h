// Configuration machinery: options declared once (key, default, help, check) in a schema.
// A run's config is the defaults, overridden by a JSON file, overridden by command-line
// values; unknown keys and bad values are errors that name the key and the source.
// Modules declare their options as typed sections (below): the struct's member
// initialisers are the defaults, its visit() names each field once with its help and
// check. The schema is made from the sections, and a resolved config is read back into them
// once, at the command; nothing below reads options by string key.
#pragma once
#include <nlohmann/json.hpp>

#include <functional>
#include <string>
#include <utility>
#include <vector>

namespace gcq {

using Json = nlohmann::json;

struct OptionSpec {
  std::string key;   // dotted, e.g. "codebook.resolution"
  Json value;        // default
  std::string help;
  // Returns "" when the value is acceptable, else what was expected ("an integer >= 1").
  std::function<std::string(const Json&)> check;
};

class Schema {
 public:
  void add(std::string key, Json value, std::string help, std::function<std::string(const Json&)> check);
  const std::vector<OptionSpec>& options() const { return options_; }
  const OptionSpec* find(const std::string& key) const;
  Json defaults() const;  // nested object
  // Applies a nested JSON object over `base`; `source` names it in errors ("run.json").
  void merge(Json& base, const Json& overlay, const std::string& source) const;
  // Applies "key" = "text" overrides; text is parsed as JSON when it parses, else a string.
  void apply(Json& base, const std::vector<std::pair<std::string, std::string>>& overrides,
             const std::string& source) const;
  void check_all(const Json& cfg, const std::string& source) const;

 private:
  std::vector<OptionSpec> options_;
};

// Reads a dotted key ("codebook.resolution") from a resolved config.
const Json& config_at(const Json& cfg, const std::string& key);

using Check = std::function<std::string(const Json&)>;

// A typed section, e.g.
//   struct TrainOptions {
//     int64_t steps = 1200;
//     template <class V> void visit(V& v) { v(steps, "steps", "optimizer steps", int_in(1, 100000000)); }
//   };
// declare_section<TrainOptions>(schema, "train") adds "train.steps" (default 1200);
// read_section<TrainOptions>(cfg, "train") fills the struct from a resolved config.
namespace section_detail {
struct Declare {
  Schema& schema;
  const std::string& prefix;
  template <class F>
  void operator()(F& field, const char* name, const std::string& help, Check check) {
    schema.add(prefix + "." + name, Json(field), help, std::move(check));
  }
};
struct Read {
  const Json& section;
  template <class F>
  void operator()(F& field, const char* name, const std::string&, const Check&) {
    field = section.at(name).template get<F>();
  }
};
}  // namespace section_detail

template <class T, class... Args>
void declare_section(Schema& schema, const std::string& prefix, const Args&... args) {
  T defaults;
  section_detail::Declare d{schema, prefix};
  defaults.visit(d, args...);
}

template <class T>
T read_section(const Json& cfg, const std::string& prefix) {
  T out;
  section_detail::Read r{config_at(cfg, prefix)};
  out.visit(r);
  return out;
}


// "a, b, c" (quote: "'a', 'b', 'c'"), for help texts and errors that list a registry's names.
std::string join_names(const std::vector<std::string>& names, bool quote = false);

// The names of a registry's entries (a table of structs with a `name`), in table order; and
// the entry named `name`, or nullptr.
template <class Table>
std::vector<std::string> entry_names(const Table& table) {
  std::vector<std::string> names;
  for (const auto& e : table) names.push_back(e.name);
  return names;
}
template <class Table>
auto find_entry(const Table& table, const std::string& name) -> decltype(&*std::begin(table)) {
  for (const auto& e : table)
    if (e.name == name) return &e;
  return nullptr;
}
[[noreturn]] void fail(const std::string& op, const std::string& msg);  // core/common.h
// The entry named `name`; else an error from `op`: "<option> must be one of 'a', 'b', got 'x'".
template <class Table>
auto entry_or_fail(const Table& table, const std::string& name, const char* op, const std::string& option)
    -> decltype(*std::begin(table)) {
  if (const auto* e = find_entry(table, name)) return *e;
  fail(op, option + " must be one of " + join_names(entry_names(table), true) + ", got '" + name + "'");
}

// Check builders.
Check int_in(int64_t lo, int64_t hi);
Check number_in(double lo, double hi, bool open_lo = false);
Check one_of(std::vector<std::string> choices);
Check true_or_false();
Check text(const std::string& what);  // any string; `what` says what it names ("a file path")

}  // namespace gcq
