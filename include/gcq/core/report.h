// Reports a person can open: one self-contained HTML file per evaluation or experiment, and
// Markdown tables. The HTML embeds every image as a base64 data URI and carries its own
// styles, so it opens from disk in any browser, with no server and nothing fetched. A few
// lines of inline script count the images that decoded and write "images: k of n loaded"
// into the page (#gcq-status): that is how the tests check, in headless Chromium, that no
// image is missing.
// Plots come from gnuplot (io.h's plot_lines): Debian's gnuplot-nox with the pngcairo
// terminal draws anti-aliased PNG line plots from a data file, well kept and scriptable, so
// the project draws no axes or glyphs of its own.
#pragma once
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace gcq {

using Table = std::vector<std::vector<std::string>>;  // rows of cells; the first row is the header

class HtmlReport {
 public:
  explicit HtmlReport(std::string title);

  void heading(const std::string& text);    // a section title
  void paragraph(const std::string& text);  // plain text (escaped)
  void table(const Table& rows, const std::string& caption = "");
  // Embeds a PNG; a missing or non-PNG file is an error naming it.
  void image(const std::string& png_path, const std::string& caption = "");
  // A collapsible block with the JSON, pretty-printed.
  void json(const nlohmann::json& j, const std::string& summary);

  std::string html() const;
  void write(const std::string& path) const;  // atomic

 private:
  std::string title_, body_;
};

std::string html_escape(const std::string& s);
std::string base64(const std::string& bytes);
// A GitHub-flavoured Markdown table (pipes in cells escaped).
std::string markdown_table(const Table& rows);
// Fixed-point with `digits` decimals; NaN and infinities print as "n/a", "inf", "-inf".
std::string fmt(double v, int digits = 2);

}  // namespace gcq
