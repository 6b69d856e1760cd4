// The option schema machinery: merging files and flags over defaults, with checks.
#include "gcq/core/config.h"

#include <cmath>
#include <limits>

#include "gcq/core/common.h"
#include "gcq/core/io.h"

namespace gcq {

namespace {

std::vector<std::string> split_key(const std::string& key) {
  std::vector<std::string> parts;
  size_t p = 0;
  while (true) {
    size_t e = key.find('.', p);
    parts.push_back(key.substr(p, e == std::string::npos ? std::string::npos : e - p));
    if (e == std::string::npos) break;
    p = e + 1;
  }
  return parts;
}

Json* slot(Json& root, const std::string& key) {
  Json* cur = &root;
  for (const auto& part : split_key(key)) {
    if (!cur->is_object()) *cur = Json::object();
    cur = &(*cur)[part];
  }
  return cur;
}

}  // namespace

Check int_in(int64_t lo, int64_t hi) {
  return [lo, hi](const Json& v) -> std::string {
    if (v.is_number_integer() && v.get<int64_t>() >= lo && v.get<int64_t>() <= hi) return "";
    return "an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]";
  };
}

Check number_in(double lo, double hi, bool open_lo) {
  return [lo, hi, open_lo](const Json& v) -> std::string {
    if (v.is_number()) {
      const double x = v.get<double>();
      if (std::isfinite(x) && (open_lo ? x > lo : x >= lo) && x <= hi) return "";
    }
    std::ostringstream os;
    os << "a number in " << (open_lo ? "(" : "[") << lo << ", " << hi << "]";
    return os.str();
  };
}

Check one_of(std::vector<std::string> choices) {
  return [choices](const Json& v) -> std::string {
    if (v.is_string())
      for (const auto& c : choices)
        if (v.get<std::string>() == c) return "";
    std::string s = "one of";
    for (const auto& c : choices) s += " '" + c + "'";
    return s;
  };
}

void Schema::add(std::string key, Json value, std::string help, std::function<std::string(const Json&)> check) {
  options_.push_back({std::move(key), std::move(value), std::move(help), std::move(check)});
}

const OptionSpec* Schema::find(const std::string& key) const {
  for (const auto& o : options_)
    if (o.key == key) return &o;
  return nullptr;
}

Json Schema::defaults() const {
  Json root = Json::object();
  for (const auto& o : options_) *slot(root, o.key) = o.value;
  return root;
}

void Schema::merge(Json& base, const Json& overlay, const std::string& source) const {
  GCQ_CHECK(overlay.is_object(), "gcq::config", source << ": expected a JSON object at the top level, got " << overlay.type_name());
  std::function<void(const Json&, const std::string&)> walk = [&](const Json& node, const std::string& prefix) {
    for (auto it = node.begin(); it != node.end(); ++it) {
      const std::string key = prefix.empty() ? it.key() : prefix + "." + it.key();
      if (const OptionSpec* o = find(key)) {
        const std::string bad = o->check ? o->check(it.value()) : "";
        GCQ_CHECK(bad.empty(), "gcq::config", source << ": " << key << " must be " << bad << ", got " << it.value().dump());
        *slot(base, key) = it.value();
      } else if (it.value().is_object()) {
        bool known_prefix = false;
        for (const auto& opt : options_) known_prefix |= opt.key.rfind(key + ".", 0) == 0;
        GCQ_CHECK(known_prefix, "gcq::config", source << ": unknown option '" << key << "'");
        walk(it.value(), key);
      } else {
        fail("gcq::config", source + ": unknown option '" + key + "' (gcq --help lists the options)");
      }
    }
  };
  walk(overlay, "");
}

void Schema::apply(Json& base, const std::vector<std::pair<std::string, std::string>>& overrides,
                   const std::string& source) const {
  for (const auto& [key, text] : overrides) {
    const OptionSpec* o = find(key);
    GCQ_CHECK(o, "gcq::config", source << ": unknown option '" << key << "'");
    GCQ_CHECK(json_depth(text) <= kMaxJsonDepth, "gcq::config",
              source << ": --" << key << ": JSON nested " << json_depth(text) << " levels deep, expected at most "
                     << kMaxJsonDepth);
    Json v = Json::parse(text, nullptr, /*allow_exceptions=*/false);
    if (v.is_discarded()) v = text;
    // Strings that look like numbers stay strings where the option is a string.
    if (o->value.is_string() && !v.is_string()) v = text;
    // A config is saved as JSON, which holds text only as UTF-8.
    if (v.is_string()) {
      try {
        (void)v.dump();
      } catch (const Json::type_error&) {
        fail("gcq::config", source + ": --" + key + " must be UTF-8 text, got bytes that are not");
      }
    }
    const std::string bad = o->check ? o->check(v) : "";
    GCQ_CHECK(bad.empty(), "gcq::config", source << ": --" << key << " must be " << bad << ", got '" << text << "'");
    *slot(base, key) = v;
  }
}

void Schema::check_all(const Json& cfg, const std::string& source) const {
  Json copy = defaults();
  merge(copy, cfg, source);
}

const Json& config_at(const Json& cfg, const std::string& key) {
  const Json* cur = &cfg;
  for (const auto& part : split_key(key)) {
    GCQ_CHECK(cur->is_object() && cur->contains(part), "gcq::config", "missing option '" << key << "'");
    cur = &(*cur)[part];
  }
  return *cur;
}

std::string join_names(const std::vector<std::string>& names, bool quote) {
  std::string out;
  for (const auto& n : names) out += (out.empty() ? "" : ", ") + (quote ? "'" + n + "'" : n);
  return out;
}

Check true_or_false() {
  return [](const Json& v) -> std::string { return v.is_boolean() ? "" : "true or false"; };
}

Check text(const std::string& what) {
  return [what](const Json& v) -> std::string { return v.is_string() ? "" : what + " (string)"; };
}

}  // namespace gcq
