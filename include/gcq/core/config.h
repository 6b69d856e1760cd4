// Configuration machinery: options declared once (key, default, help, check) in a schema.
// A run's config is the defaults, overridden by a JSON file, overridden by command-line
// values; unknown keys and bad values are errors that name the key and the source.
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
// The same, typed.
int64_t config_int(const Json& cfg, const std::string& key);
double config_double(const Json& cfg, const std::string& key);

// Check builders for Schema::add.
std::function<std::string(const Json&)> int_in(int64_t lo, int64_t hi);
std::function<std::string(const Json&)> number_in(double lo, double hi, bool open_lo = false);
std::function<std::string(const Json&)> one_of(std::vector<std::string> choices);

}  // namespace gcq
