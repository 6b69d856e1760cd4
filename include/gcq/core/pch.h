// Precompiled header: LibTorch is heavy (about 20 s a translation unit); compile it once.
#pragma once
#include <torch/torch.h>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>
