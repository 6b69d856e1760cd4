// HTML reports and Markdown tables; the report is opened in headless Chromium (Debian's
// chromium, installed by scripts/setup.sh), which must load every embedded image, and a
// screenshot of the rendered page is taken and checked.
#include <gtest/gtest.h>

#include <array>
#include <cstdio>
#include <fstream>

#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "test_util.h"

namespace gcq {
namespace {

std::string run_output(const std::string& cmd) {
  std::string out;
  FILE* p = popen(cmd.c_str(), "r");
  if (!p) return out;
  std::array<char, 4096> buf;
  while (size_t n = fread(buf.data(), 1, buf.size(), p)) out.append(buf.data(), n);
  pclose(p);
  return out;
}

std::string chromium() {
  for (const char* c : {"chromium", "chromium-browser", "google-chrome"})
    if (std::system((std::string("command -v ") + c + " >/dev/null 2>&1").c_str()) == 0) return c;
  return "";
}

std::string browser_cmd(const std::string& dir) {
  return chromium() + " --headless --no-sandbox --disable-gpu --user-data-dir=" + dir + "/profile" +
         " --virtual-time-budget=3000 ";
}

TEST(Report, Base64AndEscaping) {
  EXPECT_EQ(base64(""), "");
  EXPECT_EQ(base64("f"), "Zg==");
  EXPECT_EQ(base64("fo"), "Zm8=");
  EXPECT_EQ(base64("foo"), "Zm9v");
  EXPECT_EQ(base64("foobar"), "Zm9vYmFy");
  EXPECT_EQ(base64(std::string("\xff\x00\x10", 3)), "/wAQ");
  EXPECT_EQ(html_escape("<a href=\"x\">&</a>"), "&lt;a href=&quot;x&quot;&gt;&amp;&lt;/a&gt;");
  EXPECT_EQ(fmt(1.005, 1), "1.0");
  EXPECT_EQ(fmt(std::nan("")), "n/a");
}

TEST(Report, MarkdownTable) {
  EXPECT_EQ(markdown_table({{"a", "b|c"}, {"1", "2"}}), "| a | b\\|c |\n|---|---|\n| 1 | 2 |\n");
  auto msg = test::error_of([] { markdown_table({{"a", "b"}, {"1"}}); });
  EXPECT_NE(msg.find("row 1 has 1 cells, the header has 2"), std::string::npos) << msg;
}

TEST(Report, BadImageIsAClearError) {
  const auto dir = test::temp_dir("report_bad");
  HtmlReport r("x");
  auto msg = test::error_of([&] { r.image(dir + "/nope.png"); });
  EXPECT_NE(msg.find("nope.png: cannot open"), std::string::npos) << msg;
  std::ofstream(dir + "/fake.png") << "not a png";
  msg = test::error_of([&] { r.image(dir + "/fake.png"); });
  EXPECT_NE(msg.find("PNG signature"), std::string::npos) << msg;
}

TEST(Report, RendersInHeadlessChromiumWithEveryImage) {
  const auto browser = chromium();
  ASSERT_FALSE(browser.empty()) << "chromium is not installed (scripts/setup.sh installs it)";
  const auto dir = test::temp_dir("report_browser");
  // A plot from gnuplot and an image from save_png, as an evaluation report has.
  PlotSpec spec{"PSNR against horizon", "step", "dB", {{"run", {1, 2, 3, 4}, {28, 27.5, 27.4, 27.2}}}};
  plot_lines(dir + "/plot.png", spec);
  save_png(dir + "/strip.png", torch::rand({32, 96, 3}));
  HtmlReport r("gcq test report <&>");
  r.heading("Metrics");
  r.paragraph("PSNR is the mean over images of the per-image PSNR.");
  r.table({{"set", "PSNR (dB)"}, {"held-out", "28.13"}}, "a caption");
  r.image(dir + "/plot.png", "a gnuplot plot");
  r.image(dir + "/strip.png", "a strip");
  r.json({{"psnr", 28.13}}, "metrics.json");
  r.write(dir + "/report.html");

  const auto dom = run_output(browser_cmd(dir) + "--dump-dom file://" + dir + "/report.html 2>/dev/null");
  EXPECT_NE(dom.find("images: 2 of 2 loaded"), std::string::npos) << dom.substr(0, 2000);
  EXPECT_NE(dom.find("gcq test report &lt;&amp;&gt;"), std::string::npos);

  // The check can fail: a page whose second image is corrupt reports 1 of 2.
  auto html = r.html();
  const auto second = html.find("data:image/png;base64,", html.find("data:image/png;base64,") + 1);
  ASSERT_NE(second, std::string::npos);
  html.replace(second + 22, 40, std::string(40, 'A'));
  std::ofstream(dir + "/broken.html") << html;
  const auto broken = run_output(browser_cmd(dir) + "--dump-dom file://" + dir + "/broken.html 2>/dev/null");
  EXPECT_NE(broken.find("images: 1 of 2 loaded"), std::string::npos) << broken.substr(0, 2000);

  // A screenshot of the rendered page: the requested size, and not a blank page.
  const auto shot = dir + "/screenshot.png";
  run_output(browser_cmd(dir) + "--window-size=1100,1400 --screenshot=" + shot + " file://" + dir + "/report.html 2>&1");
  ASSERT_TRUE(file_exists(shot));
  auto img = load_png(shot);
  EXPECT_EQ(img.size(0), 1400);
  EXPECT_EQ(img.size(1), 1100);
  EXPECT_GT(img.to(torch::kFloat32).std().item<double>(), 5.0) << "the screenshot is blank";
}

}  // namespace
}  // namespace gcq
