// The episode folder: the user's own observation–action data, in a documented format
// (docs/datasets.md), and the dataset that trains on it (data.name episodes, data.dir
// FOLDER). Any built-in dataset but the maze writes its training episodes in it
// (gcq dataset); the maze keeps its own folder format.
//
//   meta.json     {"format": "gcq-episodes", "version": 1, "name": where it came from,
//                  "episodes": E, "frames": L, "image": H (= W),
//                  "actions": [A names], "moves": [[G moves] per action] (stay, +theta,
//                  -theta, +phi, -phi: the action map), "state": [S names] (may be empty)}
//   frames.npy    uint8 (E, L, H, H, 3); or, with "frame_files": "png" (or "jpg") in
//                 meta.json, frames/EEEEEE/TTTT.png: episode E's frame T, H x H, RGB (gray
//                 and RGBA files are read as RGB)
//   actions.npy   int64 (E, L-1): the effective action from frame t to t+1
//   intended.npy  int64 (E, L-1), optional: the action chosen (a blocked move's effective
//                 action is a stay, an action whose moves are all "stay")
//   worlds.npy    int64 (E), optional: each episode's world (default: one world each)
//   state.npy     int64 (E, L, S), optional: the state meta.json names
//
// meta.json is removed first and written last, so an interrupted save leaves a folder that
// fails to load, never one that loads wrong.
#pragma once
#include <memory>
#include <string>
#include <vector>

#include "gcq/data/dataset.h"

namespace gcq {

struct EpisodeFolder {
  std::string name;                              // the dataset it came from
  std::vector<std::string> actions;              // (A) names
  std::vector<std::vector<std::string>> moves;   // (A, G)
  std::vector<std::string> state_names;          // (S)
  Episodes episodes;                             // frames, actions, intended (optional), state (E, L, S)
  torch::Tensor worlds;                          // int64 (E)
};

// frame_files "npy" (frames.npy) or "png" (one PNG a frame under frames/); the other form is
// removed.
void save_episode_folder(const std::string& dir, const EpisodeFolder& folder, const std::string& frame_files = "npy");
// Errors name the file and what was expected and found: missing files, dtypes, shapes,
// actions outside the map, an effective action that is neither the intended one nor a stay.
EpisodeFolder load_episode_folder(const std::string& dir);
// A summary of a folder for gcq dataset: episodes, frames, worlds, actions.
std::string describe_episode_folder(const EpisodeFolder& folder, const std::string& dir);
// A built-in dataset's save(): its training episodes, then `unseen` episodes of its unseen
// worlds, with their world ids (the unseen ones must be the largest, so that the folder's
// last data.heldout_worlds worlds are they) and state names. Returns the summary.
std::string save_dataset_folder(const Dataset& dataset, const std::string& dir, const Episodes& train,
                                const torch::Tensor& train_worlds, const Episodes& unseen,
                                const torch::Tensor& unseen_worlds, std::vector<std::string> state_names,
                                const std::string& frame_files = "npy");
// The path of episode e's frame t in a folder of frame files ("png" or "jpg").
std::string frame_file(const std::string& dir, int64_t e, int64_t t, const std::string& ext);

std::unique_ptr<Dataset> make_episodes_data(const RunConfig& config);

}  // namespace gcq
