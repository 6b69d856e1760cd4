// The registry of datasets.
#include "gcq/data/dataset.h"

#include "gcq/core/common.h"
#include "gcq/data/maze_data.h"

namespace gcq {

Episodes Episodes::slice(int64_t first, int64_t count) const {
  return {frames.narrow(0, first, count), actions.narrow(0, first, count), state.narrow(0, first, count)};
}

const std::vector<DatasetInfo>& dataset_registry() {
  static const std::vector<DatasetInfo> registry = {
      {"maze", "the built-in 2D maze: random walks of an agent (red) toward nothing in particular, a goal (green)",
       make_maze_data},
  };
  return registry;
}

std::vector<std::string> dataset_names() {
  std::vector<std::string> names;
  for (const auto& d : dataset_registry()) names.push_back(d.name);
  return names;
}

std::unique_ptr<Dataset> make_dataset(const RunConfig& config) {
  for (const auto& d : dataset_registry())
    if (d.name == config.data.name) return d.make(config);
  fail("gcq::make_dataset", "data.name must be one of " + join_names(dataset_names(), true) + ", got '" +
                                config.data.name + "'");
}

}  // namespace gcq
