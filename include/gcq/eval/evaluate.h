// Evaluating a trained world model (gcq eval, gcq predict) on its dataset: metrics per
// prediction horizon with the repeat-last-frame baseline, the map's equivariance (GCQ codes),
// feature distances, report.html, and prediction strips.
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "gcq/data/dataset.h"
#include "gcq/eval/features.h"
#include "gcq/models/model.h"
#include "gcq/options.h"

namespace gcq {

// For a dataset of single images (Dataset::is_static): reconstruction alone (static_scores of
// eval.images test images per set, beside the mean training image), a grid of images and
// their reconstructions, report.html.
// Otherwise, evaluates prediction on held-out episodes of the training worlds and on unseen worlds: PSNR
// (per image, range 1), SSIM and the dataset's frame metrics per horizon step, each beside the
// repeat-last-frame row; for GCQ codes, codebook usage and the map;
// with eval.fd, FD-gcqnet (and FID with eval.inception) and KID at eval.fd_horizons with the
// real-vs-real floor; bits per clip. Writes metrics.json, report.html (self-contained) and its
// PNGs into out_dir; returns the metrics.
Json evaluate_world_model(const std::string& run_dir, const std::string& out_dir, const Json& overrides);

// One evaluation set (held-out episodes of the training worlds, or unseen worlds):
// reconstruction of the eval.context frames, open-loop prediction of eval.horizon frames and
// the repeat-last-frame row, scored by PSNR, SSIM and the dataset's frame metrics; with GCQ
// codes, also code usage and the map's equivariance over all frames.
Json evaluate_set(WorldModel& model, const EvalOptions& eval, const Dataset& dataset, bool unseen);

// Single images, each encoded and decoded alone as a one-frame clip: `images` frames of the
// held-out episodes (of one frame each for a dataset of single images, else of four) or of
// unseen worlds, scored by PSNR, SSIM and the dataset's frame metrics, with the code usage
// (codes used of K, perplexity) and bits per image.
Json static_scores(WorldModel& model, const Dataset& dataset, bool unseen, int64_t images);

// The gcqnet-v2 weights used when eval.featnet is empty: $GCQ_CACHE/gcqnet-v2.pt, else
// $XDG_CACHE_HOME/gcq/..., else ~/.cache/gcq/... (trained there on first use).
std::string default_featnet_path();
// gcqnet (eval.featnet, or the default file, trained when missing), then Inception when
// eval.inception names a weights file.
std::vector<std::unique_ptr<FeatureExtractor>> eval_feature_extractors(const EvalOptions& eval);

// Writes PNG strips (context | prediction | ground truth) of a few held-out episodes,
// predicted from their `actions`: "intended" (the model judges moves; an error when the model
// has no move-validity head or the data no intended actions), "effective", or "auto"
// (intended where both are there).
std::string predict_strips(const std::string& run_dir, const std::string& out_dir, int64_t episodes, int64_t context,
                           int64_t horizon, bool unseen, const std::string& actions = "auto");
// The same with a loaded model (eval mode) and its config.
std::string predict_strips(WorldModel& model, const RunConfig& config, const std::string& out_dir, int64_t episodes,
                           int64_t context, int64_t horizon, bool unseen, const std::string& actions = "auto");

}  // namespace gcq
