// MPI3D (data.name mpi3d, data.file mpi3d_real.npz): a robot arm's object photographed under
// seven factors (object colour, object shape, object size, camera height, background colour,
// horizontal axis, vertical axis), read from numpy's .npz ('images', uint8 (N, 64, 64, 3)
// in the C order of the factors) and walked as a factor-walk dataset (data/factor_walk.h).
// Left out: the archive's other members (MPI3D's own labels are implied by the order).
#pragma once
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "gcq/data/dataset.h"

namespace gcq {

constexpr int kMpi3dFactors = 7;
extern const char* const kMpi3dFactorNames[kMpi3dFactors];

// The published layouts by image count: 460800 -> (4, 4, 2, 3, 3, 40, 40), 1036800 ->
// (6, 6, 2, 3, 3, 40, 40); empty for any other count.
std::vector<int64_t> mpi3d_published_layout(int64_t images);
// The layout of an archive of `images` images: `factors` ("a,b,c,d,e,f,g", data.factors)
// when given, whose product must be the count; else the published one. Errors name `where`.
std::vector<int64_t> mpi3d_layout(int64_t images, const std::string& factors, const std::string& where);

std::unique_ptr<Dataset> make_mpi3d_data(const RunConfig& config);

}  // namespace gcq
