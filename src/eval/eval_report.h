// What evaluate.cpp asks of eval_report.cpp.
#pragma once

#include <string>
#include <utility>
#include <vector>

#include "gcq/core/config.h"
#include "gcq/data/dataset.h"
#include "gcq/models/model.h"
#include "gcq/options.h"

namespace gcq::detail {

// The run's training curves (metrics.jsonl) as plots in out_dir; the PNGs with their captions.
std::vector<std::pair<std::string, std::string>> training_plots(const std::string& run_dir, const std::string& out_dir);
// The horizon plots of an evaluation's metrics (PSNR, SSIM, the dataset's "right" frame
// metrics per set, each beside the repeat-last-frame row; feature distances with their
// floor): a pure function of metrics.json. Returns the feature-distance PNGs with captions.
std::vector<std::pair<std::string, std::string>> write_eval_plots(const Json& metrics, const Dataset& dataset,
                                                                  const std::string& out_dir);
// out_dir/report.html: the figures, the tables and the samples of an evaluation.
void write_eval_report(WorldModel& model, const RunConfig& rc, const Dataset& dataset, const Json& metrics,
                       const std::vector<std::pair<std::string, std::string>>& fd_pngs, const std::string& run_dir,
                       const std::string& out_dir);

}  // namespace gcq::detail
