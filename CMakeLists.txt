# gcq: Grid-like Code Quantization in C++ on LibTorch.
# One library (libgcq), one command-line program (gcq), one test binary, benchmarks.
cmake_minimum_required(VERSION 3.18)
project(gcq LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

# ccache with precompiled headers needs these sloppiness settings.
find_program(GCQ_CCACHE ccache)
if(GCQ_CCACHE)
  set(CMAKE_CXX_COMPILER_LAUNCHER ${CMAKE_COMMAND} -E env
      CCACHE_SLOPPINESS=pch_defines,time_macros,include_file_mtime,include_file_ctime
      ${GCQ_CCACHE})
endif()

# Sanitizers for gcq's own code (LibTorch and the system libraries stay uninstrumented):
# -DGCQ_SANITIZE=address,undefined; scripts/test.sh --sanitize builds and runs the suite this way.
set(GCQ_SANITIZE "" CACHE STRING "Sanitizers to build with (-fsanitize=...), e.g. address,undefined; empty for none")
if(GCQ_SANITIZE)
  # Undefined behaviour aborts instead of printing and going on, so it fails the test that meets it.
  # -g1 gives the stack traces file and line at little cost in build time.
  add_compile_options(-fsanitize=${GCQ_SANITIZE} -fno-omit-frame-pointer -g1)
  add_link_options(-fsanitize=${GCQ_SANITIZE})
  if(GCQ_SANITIZE MATCHES "undefined")
    # GCC's "undefined" leaves out float-to-integer conversions of out-of-range values: added here.
    add_compile_options(-fsanitize=float-cast-overflow -fno-sanitize-recover=undefined,float-cast-overflow)
    add_link_options(-fsanitize=float-cast-overflow)
  endif()
endif()

# Position-independent code everywhere: the Python module (python/) links the library into a
# shared object, and the precompiled header serves every target only when all are compiled
# alike (-fPIC throughout, not the compiler's default -fPIE for some).
add_compile_options(-fPIC)

find_package(Torch REQUIRED)
find_package(PNG REQUIRED)
find_package(JPEG REQUIRED)
find_package(nlohmann_json REQUIRED)
find_package(CLI11 REQUIRED)
find_package(Threads REQUIRED)
find_package(ZLIB REQUIRED)
find_package(BLAS REQUIRED)  # cblas_sgemm for the fused attention (libblas.so.3: OpenBLAS via Debian's alternatives)
find_package(PkgConfig REQUIRED)
pkg_check_modules(HDF5 REQUIRED IMPORTED_TARGET hdf5)        # the real 3dshapes.h5 (Debian's serial HDF5)
pkg_check_modules(MINIZIP REQUIRED IMPORTED_TARGET minizip)  # MPI3D's .npz archives

# Unity builds: each translation unit pays about 13 s for LibTorch's headers even with the
# precompiled header, so a fresh build groups sources into a few units: 8 minutes on two cores
# instead of about 26 (3,100 CPU seconds one file a unit). Configure with
# -DGCQ_UNITY_BUILD=OFF for quicker one-file rebuilds.
option(GCQ_UNITY_BUILD "Compile the library and the tests in a few combined translation units" ON)
if(GCQ_UNITY_BUILD)
  set(CMAKE_UNITY_BUILD ON)
  set(CMAKE_UNITY_BUILD_BATCH_SIZE 8)
endif()

# The file loaders and the core files they use: the sources that the fuzz build compiles with
# coverage (fuzz/CMakeLists.txt).
set(GCQ_LOADER_SOURCES
  src/core/common.cpp
  src/core/io.cpp
  src/core/npz.cpp
  src/core/config.cpp
  src/options.cpp
  src/core/checkpoint.cpp
  src/data/images.cpp
  src/data/episodes.cpp
  src/data/shapes_file.cpp
  src/data/factor_walk.cpp
  src/core/simd.cpp
)

# The fuzz build (clang): only the loaders and their fuzz targets (fuzz/CMakeLists.txt).
option(GCQ_FUZZ "Build the libFuzzer targets of the file loaders (clang) instead of gcq" OFF)
if(GCQ_FUZZ)
  add_subdirectory(fuzz)
  return()
endif()

# LibTorch's at::parallel_for is a header template: without -fopenmp in gcq's own units it
# compiles to a plain serial loop there (the attention and the quantizer's matchers ran on
# one thread whatever the thread setting). LibTorch itself is built on OpenMP.
find_package(OpenMP REQUIRED)

add_library(gcq ${GCQ_LOADER_SOURCES}
  src/cann/cann.cpp
  src/cann/codebook.cpp
  src/quantizers/gcq.cpp
  src/quantizers/gcq_fused.cpp
  src/quantizers/gcq_infer.cpp
  src/quantizers/quantizer.cpp
  src/quantizers/vq.cpp
  src/quantizers/fsq.cpp
  src/core/distributed.cpp
  src/data/maze.cpp
  src/data/maze_metrics.cpp
  src/data/dataset.cpp
  src/data/maze_data.cpp
  src/data/photo.cpp
  src/data/shapes.cpp
  src/data/mpi3d.cpp
  src/nets/attention.cpp
  src/nets/linear.cpp
  src/nets/backbones.cpp
  src/eval/metrics.cpp
  src/eval/features.cpp
  src/eval/gcqnet.cpp
  src/eval/gcqnet_train.cpp
  src/eval/inception.cpp
  src/core/report.cpp
  src/models/world_model.cpp
  src/models/model.cpp
  src/models/validity.cpp
  src/models/tokenizer.cpp
  src/models/two_stage.cpp
  src/models/lapo.cpp
  src/models/export.cpp
  src/eval/map_metrics.cpp
  src/plan/planner.cpp
  src/plan/code_state.cpp
  src/plan/greedy.cpp
  src/plan/map.cpp
  src/plan/model.cpp
  src/plan/lrta.cpp
  src/plan/sight.cpp
  src/plan/readers.cpp
  src/plan/evaluate.cpp
  src/plan/inverse.cpp
  src/eval/evaluate.cpp
  src/eval/inferred_actions.cpp
  src/eval/eval_report.cpp
  src/train/adam.cpp
  src/train/train.cpp
  src/train/train_lapo.cpp
  src/experiments/experiment.cpp
  src/experiments/compare.cpp
)
if(GCQ_UNITY_BUILD)
  # Combined units by hand: the loaders (which the fuzz build compiles instrumented and links
  # ahead of this library) in units of their own, so that linking never pulls in a second copy
  # of one inside a unit of other sources; the rest eight sources a unit.
  set_target_properties(gcq PROPERTIES UNITY_BUILD_MODE GROUP)
  function(gcq_unity_groups prefix size)
    set(n 0)
    foreach(src IN LISTS ARGN)
      math(EXPR g "${n} / ${size}")
      set_source_files_properties(${src} PROPERTIES UNITY_GROUP ${prefix}${g})
      math(EXPR n "${n} + 1")
    endforeach()
  endfunction()
  gcq_unity_groups(loaders 5 ${GCQ_LOADER_SOURCES})
  get_target_property(gcq_sources gcq SOURCES)
  list(REMOVE_ITEM gcq_sources ${GCQ_LOADER_SOURCES})
  gcq_unity_groups(library 8 ${gcq_sources})
endif()
target_include_directories(gcq PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(gcq PUBLIC ${TORCH_LIBRARIES} OpenMP::OpenMP_CXX nlohmann_json::nlohmann_json PNG::PNG JPEG::JPEG ZLIB::ZLIB Threads::Threads ${BLAS_LIBRARIES})
target_link_libraries(gcq PRIVATE PkgConfig::HDF5 PkgConfig::MINIZIP)
# oneDNN's sgemm for the linear layers (nets/linear.h): LibTorch already loads Debian's
# libdnnl; its headers come with libdnnl-dev. Without them the layers use BLAS alone.
find_path(GCQ_DNNL_INCLUDE oneapi/dnnl/dnnl.h)
find_library(GCQ_DNNL_LIBRARY dnnl)
if(GCQ_DNNL_INCLUDE AND GCQ_DNNL_LIBRARY)
  target_include_directories(gcq PRIVATE ${GCQ_DNNL_INCLUDE})
  target_link_libraries(gcq PRIVATE ${GCQ_DNNL_LIBRARY})
  # Its own unit, so that the definition reaches it alone.
  set_source_files_properties(src/nets/linear.cpp PROPERTIES COMPILE_DEFINITIONS GCQ_HAVE_DNNL SKIP_UNITY_BUILD_INCLUSION ON)
  message(STATUS "gcq: oneDNN ${GCQ_DNNL_LIBRARY} for the linear layers")
else()
  message(STATUS "gcq: no oneDNN headers (libdnnl-dev): the linear layers use BLAS alone")
endif()
# The feature net's trainer: no fused multiply-adds, so that its weights are the same bits on
# every compiler and CPU (gcqnet_train.h); a unit of its own, so that the flag reaches it alone.
set_source_files_properties(src/eval/gcqnet_train.cpp PROPERTIES COMPILE_OPTIONS "-ffp-contract=off;-Wno-psabi"
                            SKIP_UNITY_BUILD_INCLUSION ON)
target_compile_options(gcq PUBLIC ${TORCH_CXX_FLAGS} -Wall -Wextra -Wno-unused-parameter)
target_precompile_headers(gcq PUBLIC include/gcq/core/pch.h)

add_executable(gcq_cli apps/gcq.cpp)
set_target_properties(gcq_cli PROPERTIES OUTPUT_NAME gcq)
target_link_libraries(gcq_cli PRIVATE gcq CLI11::CLI11)
target_precompile_headers(gcq_cli REUSE_FROM gcq)

# Debian's python3 first: python3-torch is its (the Python module and the Python tests use it).
find_program(GCQ_PYTHON3 python3 PATHS /usr/bin NO_DEFAULT_PATH)
find_program(GCQ_PYTHON3 python3)

# The Python module gcq (python/gcq, docs/python.md): python/module.cpp compiled against the
# system's PyTorch, which runs on the same LibTorch, into build/python/gcq. Built when Python's
# headers, pybind11 and PyTorch's libtorch_python are there; not in sanitized builds (an
# uninstrumented python3 cannot load an instrumented module).
option(GCQ_PYTHON "Build the Python module (needs python3-dev, pybind11-dev, python3-torch)" ON)
set(GCQ_PYTHON_MODULE OFF)
if(GCQ_PYTHON AND GCQ_PYTHON3 AND NOT GCQ_SANITIZE)
  set(Python3_EXECUTABLE ${GCQ_PYTHON3})
  find_package(Python3 COMPONENTS Interpreter Development.Module)
  find_package(pybind11 CONFIG QUIET)
  find_library(GCQ_TORCH_PYTHON_LIBRARY torch_python HINTS "${TORCH_INSTALL_PREFIX}/lib")
  if(Python3_FOUND AND pybind11_FOUND AND GCQ_TORCH_PYTHON_LIBRARY)
    pybind11_add_module(gcq_python MODULE NO_EXTRAS python/module.cpp python/module_train.cpp)
    set_target_properties(gcq_python PROPERTIES OUTPUT_NAME _gcq
                          LIBRARY_OUTPUT_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}/python/gcq)
    target_link_libraries(gcq_python PRIVATE gcq ${GCQ_TORCH_PYTHON_LIBRARY})
    # Its own flags (hidden visibility, Python's headers) rule out the library's precompiled header.
    set_target_properties(gcq_python PROPERTIES DISABLE_PRECOMPILE_HEADERS ON)
    configure_file(python/gcq/__init__.py ${CMAKE_CURRENT_BINARY_DIR}/python/gcq/__init__.py COPYONLY)
    set(GCQ_PYTHON_MODULE ON)
  else()
    message(STATUS "gcq: not building the Python module (needs python3-dev, pybind11-dev and python3-torch)")
  endif()
endif()

option(GCQ_BUILD_TESTS "Build the test suite" ON)
if(GCQ_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  add_executable(gcq_tests
    tests/test_cann.cpp
    tests/test_quantizer.cpp
    tests/test_io.cpp
    tests/test_checkpoint.cpp
    tests/test_maze.cpp
    tests/test_nets.cpp
    tests/test_nets_kernels.cpp
    tests/test_world_model.cpp
    tests/test_train.cpp
    tests/test_planning.cpp
    tests/test_metrics.cpp
    tests/test_features.cpp
    tests/test_gcqnet.cpp
    tests/test_report.cpp
    tests/test_first_use.cpp
    tests/test_map_metrics.cpp
    tests/test_dataset.cpp
    tests/test_photo.cpp
    tests/test_images.cpp
    tests/test_models.cpp
    tests/test_validity.cpp
    tests/test_quantizers.cpp
    tests/test_factor_files.cpp
    tests/test_reliability.cpp
    tests/test_distributed.cpp
    tests/test_fuzz_regressions.cpp
    tests/test_export.cpp
    tests/test_unknown_actions.cpp
  )
  target_include_directories(gcq_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/tests)
  # The tests write small HDF5 and .npz files of their own.
  target_link_libraries(gcq_tests PRIVATE gcq GTest::gtest GTest::gtest_main PkgConfig::HDF5 PkgConfig::MINIZIP)
  target_precompile_headers(gcq_tests REUSE_FROM gcq)
  target_compile_definitions(gcq_tests PRIVATE
    GCQ_CLI_PATH="$<TARGET_FILE:gcq_cli>" GCQ_SOURCE_DIR="${CMAKE_CURRENT_SOURCE_DIR}")
  add_dependencies(gcq_tests gcq_cli)
  include(GoogleTest)
  # Each test's time limit; the sanitized build runs gcq's own code several times slower (the
  # quick main job, 2 minutes here, ran past 15 minutes under the sanitizers).
  if(GCQ_SANITIZE)
    set(GCQ_TEST_TIMEOUT 2400)
  else()
    # (the quick main job takes about 2 minutes alone, and ran past 300 s on two cores that
    # other builds shared)
    set(GCQ_TEST_TIMEOUT 600)
  endif()
  gtest_discover_tests(gcq_tests DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT ${GCQ_TEST_TIMEOUT})

  # The Python reference (python/gcq_reference.py) against the C++ model: gcq_pyref_cases
  # writes exports, batches and C++ outputs; tests/test_pyref.py checks them (skipped, exit
  # 77, when python3 cannot import torch). Debian's python3 first: python3-torch is its.
  add_executable(gcq_pyref_cases tests/pyref_cases.cpp)
  target_include_directories(gcq_pyref_cases PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/tests)
  target_link_libraries(gcq_pyref_cases PRIVATE gcq)
  target_precompile_headers(gcq_pyref_cases REUSE_FROM gcq)
  add_dependencies(gcq_tests gcq_pyref_cases)
  if(GCQ_PYTHON3)
    add_test(NAME PyRef.AgreesWithCpp
             COMMAND ${GCQ_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/tests/test_pyref.py
                     $<TARGET_FILE:gcq_pyref_cases> ${CMAKE_CURRENT_BINARY_DIR}/pyref_cases)
    set_tests_properties(PyRef.AgreesWithCpp PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 600)
    # The Python module through a user's eyes (tests/test_python.py): skipped, exit 77, when it
    # is not built or python3 cannot import torch.
    add_test(NAME Python.Module
             COMMAND ${GCQ_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/tests/test_python.py
                     ${CMAKE_CURRENT_BINARY_DIR}/python $<TARGET_FILE:gcq_cli> ${CMAKE_CURRENT_BINARY_DIR}/python_tests)
    set_tests_properties(Python.Module PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 600)
    # The docs' generated tables are the ones their committed result files give.
    add_test(NAME Figures.DocsAreTheirResultFiles
             COMMAND ${GCQ_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/scripts/figures.py check-all)
  endif()
endif()

option(GCQ_BUILD_BENCH "Build the benchmarks" ON)
if(GCQ_BUILD_BENCH)
  foreach(bench bench_quantizer bench_attention bench_planning bench_predict bench_train_step)
    add_executable(${bench} bench/${bench}.cpp)
    target_include_directories(${bench} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/tests)  # reference.h, oracle.h, pyref_case.h
    target_link_libraries(${bench} PRIVATE gcq)
    target_precompile_headers(${bench} REUSE_FROM gcq)
  endforeach()
endif()
