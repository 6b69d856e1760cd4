// The factor-walk datasets' data.* options (data/shapes.h, data/mpi3d.h): their files.
#pragma once
#include <cstdint>
#include <string>

#include "gcq/core/config.h"

namespace gcq {

struct FactorFileOptions {
  std::string file;     // shapes: 3dshapes.h5 (empty: the renderer); mpi3d: the .npz
  std::string factors;  // mpi3d: "a,b,c,d,e,f,g", a layout other than the published ones

  template <class V>
  void visit(V& v) {
    v(file, "file",
      "shapes: the real 3dshapes.h5 (HDF5); mpi3d: the .npz file; empty for shapes: the built-in renderer",
      text("a file path"));
    v(factors, "factors",
      "mpi3d: the factor sizes \"a,b,c,d,e,f,g\" (object colour, shape, size, camera height, background colour, "
      "horizontal axis, vertical axis) of an archive in neither published layout; their product is its image "
      "count. Empty: told by the count (460800 or 1036800 images)",
      [](const Json& j) -> std::string {
        const std::string want = "empty or seven comma-separated integers >= 1 (\"4,4,2,3,3,40,40\")";
        if (!j.is_string()) return want;
        const std::string s = j.get<std::string>();
        if (s.empty()) return "";
        int sizes = 0;
        bool digit = false;
        for (size_t i = 0; i <= s.size(); ++i) {
          if (i == s.size() || s[i] == ',') {
            if (!digit) return want;
            ++sizes, digit = false;
          } else if (s[i] >= '0' && s[i] <= '9') {
            if (!digit && s[i] == '0' && (i + 1 == s.size() || s[i + 1] == ',')) return want;
            digit = true;
          } else if (s[i] != ' ') {
            return want;
          }
        }
        return sizes == 7 ? "" : want;
      });
  }
};

}  // namespace gcq
