// Self-contained HTML reports and Markdown tables.
#include "gcq/core/report.h"

#include <cmath>
#include <cstdio>
#include <fstream>
#include <iterator>
#include <sstream>

#include "gcq/core/common.h"

namespace gcq {

std::string html_escape(const std::string& s) {
  std::string out;
  out.reserve(s.size());
  for (char c : s) {
    switch (c) {
      case '&': out += "&amp;"; break;
      case '<': out += "&lt;"; break;
      case '>': out += "&gt;"; break;
      case '"': out += "&quot;"; break;
      default: out += c;
    }
  }
  return out;
}

std::string base64(const std::string& in) {
  static const char* k = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string out;
  out.reserve((in.size() + 2) / 3 * 4);
  size_t i = 0;
  for (; i + 2 < in.size(); i += 3) {
    const uint32_t v = (uint8_t(in[i]) << 16) | (uint8_t(in[i + 1]) << 8) | uint8_t(in[i + 2]);
    out += {k[v >> 18], k[(v >> 12) & 63], k[(v >> 6) & 63], k[v & 63]};
  }
  if (i + 1 == in.size()) {
    const uint32_t v = uint8_t(in[i]) << 16;
    out += {k[v >> 18], k[(v >> 12) & 63], '=', '='};
  } else if (i + 2 == in.size()) {
    const uint32_t v = (uint8_t(in[i]) << 16) | (uint8_t(in[i + 1]) << 8);
    out += {k[v >> 18], k[(v >> 12) & 63], k[(v >> 6) & 63], '='};
  }
  return out;
}

std::string fmt(double v, int digits) {
  if (std::isnan(v)) return "n/a";
  if (std::isinf(v)) return v > 0 ? "inf" : "-inf";
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", digits, v);
  return buf;
}

std::string markdown_table(const Table& rows) {
  GCQ_CHECK(!rows.empty(), "gcq::markdown_table", "a table needs at least a header row");
  auto cell = [](const std::string& s) {
    std::string out;
    for (char c : s) out += c == '|' ? std::string("\\|") : c == '\n' ? std::string(" ") : std::string(1, c);
    return out;
  };
  std::string out;
  for (size_t r = 0; r < rows.size(); ++r) {
    GCQ_CHECK(rows[r].size() == rows[0].size(), "gcq::markdown_table",
              "row " << r << " has " << rows[r].size() << " cells, the header has " << rows[0].size());
    out += "|";
    for (const auto& c : rows[r]) out += " " + cell(c) + " |";
    out += "\n";
    if (r == 0) {
      out += "|";
      for (size_t c = 0; c < rows[0].size(); ++c) out += "---|";
      out += "\n";
    }
  }
  return out;
}

HtmlReport::HtmlReport(std::string title) : title_(std::move(title)) {}

void HtmlReport::heading(const std::string& text) { body_ += "<h2>" + html_escape(text) + "</h2>\n"; }

void HtmlReport::paragraph(const std::string& text) { body_ += "<p>" + html_escape(text) + "</p>\n"; }

void HtmlReport::table(const Table& rows, const std::string& caption) {
  GCQ_CHECK(!rows.empty(), "gcq::HtmlReport::table", "a table needs at least a header row");
  body_ += "<table>\n";
  if (!caption.empty()) body_ += "<caption>" + html_escape(caption) + "</caption>\n";
  for (size_t r = 0; r < rows.size(); ++r) {
    GCQ_CHECK(rows[r].size() == rows[0].size(), "gcq::HtmlReport::table",
              "row " << r << " has " << rows[r].size() << " cells, the header has " << rows[0].size());
    body_ += "<tr>";
    for (const auto& c : rows[r]) body_ += (r == 0 ? "<th>" : "<td>") + html_escape(c) + (r == 0 ? "</th>" : "</td>");
    body_ += "</tr>\n";
  }
  body_ += "</table>\n";
}

void HtmlReport::image(const std::string& png_path, const std::string& caption) {
  std::ifstream f(png_path, std::ios::binary);
  GCQ_CHECK(f.good(), "gcq::HtmlReport::image", png_path << ": cannot open the image to embed");
  std::string bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  GCQ_CHECK(bytes.size() >= 8 && bytes.compare(0, 8, "\x89PNG\r\n\x1a\n") == 0, "gcq::HtmlReport::image",
            png_path << ": expected a PNG file, got " << bytes.size() << " bytes that do not start with the PNG signature");
  body_ += "<figure><img alt=\"" + html_escape(caption.empty() ? png_path : caption) + "\" src=\"data:image/png;base64," +
           base64(bytes) + "\">";
  if (!caption.empty()) body_ += "<figcaption>" + html_escape(caption) + "</figcaption>";
  body_ += "</figure>\n";
}

void HtmlReport::json(const nlohmann::json& j, const std::string& summary) {
  body_ += "<details><summary>" + html_escape(summary) + "</summary><pre>" + html_escape(j.dump(2)) + "</pre></details>\n";
}

std::string HtmlReport::html() const {
  std::ostringstream o;
  o << "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n<title>" << html_escape(title_)
    << "</title>\n<style>\n"
       "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}\n"
       "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:.3em .6em;text-align:right}\n"
       "th{background:#eee}td:first-child,th:first-child{text-align:left}caption{text-align:left;color:#555;padding:.3em 0}\n"
       "img{max-width:100%;image-rendering:pixelated;border:1px solid #ddd}figure{margin:1em 0}\n"
       "figcaption{color:#555;font-size:.9em}pre{background:#f6f6f6;padding:.6em;overflow:auto;font-size:.8em}\n"
       "#gcq-status{color:#777;font-size:.8em}\n"
       "</style></head><body>\n<h1>"
    << html_escape(title_) << "</h1>\n"
    << body_
    << "<p id=\"gcq-status\">images: not checked (scripts disabled)</p>\n"
       "<script>\nwindow.addEventListener('load',function(){var im=document.images,ok=0;"
       "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}"
       "document.getElementById('gcq-status').textContent='images: '+ok+' of '+im.length+' loaded';});\n</script>\n"
       "</body></html>\n";
  return o.str();
}

void HtmlReport::write(const std::string& path) const {
  const auto text = html();
  atomic_write(path, [&](std::ostream& o) { o << text; });
}

}  // namespace gcq
