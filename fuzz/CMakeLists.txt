# The fuzz build (clang, -DGCQ_FUZZ=ON): libFuzzer targets for every file loader. The
# loaders' sources are compiled here with coverage, ASan and UBSan; the rest of gcq that they
# reach (the dataset and model registries behind the option schema, the codebook) is linked
# from the normal build's libgcq.a (GCQ_FUZZ_BASE), so that the fuzz build compiles ten of
# gcq's sources, not the whole library. The normal build's objects of these same sources are
# never pulled in: the instrumented objects are linked whole, before libgcq.a is searched.
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "GCQ_FUZZ needs clang (-DCMAKE_CXX_COMPILER=clang++): libFuzzer is clang's")
endif()
set(GCQ_FUZZ_BASE "${PROJECT_SOURCE_DIR}/build/libgcq.a" CACHE FILEPATH
    "the normal build's libgcq.a, for the parts of gcq the fuzz targets reach but do not fuzz")
if(NOT EXISTS "${GCQ_FUZZ_BASE}")
  message(FATAL_ERROR "GCQ_FUZZ_BASE: ${GCQ_FUZZ_BASE} does not exist; build gcq first (scripts/setup.sh)")
endif()

set(GCQ_SANITIZE -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer -g -O1)

list(TRANSFORM GCQ_LOADER_SOURCES PREPEND ${PROJECT_SOURCE_DIR}/ OUTPUT_VARIABLE gcq_loader_paths)
add_library(gcq_loaders OBJECT ${gcq_loader_paths})
target_include_directories(gcq_loaders PUBLIC ${PROJECT_SOURCE_DIR}/include)
target_compile_options(gcq_loaders PUBLIC ${TORCH_CXX_FLAGS} ${GCQ_SANITIZE} -Wall -Wextra -Wno-unused-parameter)
# Public: the targets and the seed writer reuse the loaders' precompiled header, which must
# have been built with the same features.
target_compile_options(gcq_loaders PUBLIC -fsanitize=fuzzer-no-link)
target_link_options(gcq_loaders PUBLIC -fsanitize=address,undefined)
target_link_libraries(gcq_loaders PUBLIC
  ${GCQ_FUZZ_BASE} ${TORCH_LIBRARIES} nlohmann_json::nlohmann_json PNG::PNG JPEG::JPEG ZLIB::ZLIB
  Threads::Threads ${BLAS_LIBRARIES} PkgConfig::HDF5 PkgConfig::MINIZIP
  gomp)  # libgcq.a's units are GCC's, built with -fopenmp
# libgcq.a's linear layers call oneDNN when the normal build found it.
find_library(GCQ_DNNL_LIBRARY dnnl)
if(GCQ_DNNL_LIBRARY)
  target_link_libraries(gcq_loaders PUBLIC ${GCQ_DNNL_LIBRARY})
endif()
target_precompile_headers(gcq_loaders PUBLIC ${PROJECT_SOURCE_DIR}/include/gcq/core/pch.h)

# One fuzzing program for every target (fuzz/targets.h), run as fuzz_<target>: links to it;
# as fuzz_seeds it writes the seed corpora (fuzz/seeds.cpp, with the tests' HDF5 and zip
# writers).
add_executable(fuzz_gcq fuzz_main.cpp seeds.cpp)
target_include_directories(fuzz_gcq PRIVATE ${PROJECT_SOURCE_DIR}/tests)
# The loaders as objects, so that all of them are in before libgcq.a is searched: a symbol
# of theirs always comes from the instrumented copy.
target_link_libraries(fuzz_gcq PRIVATE gcq_loaders)
target_link_options(fuzz_gcq PRIVATE -fsanitize=fuzzer)
target_precompile_headers(fuzz_gcq REUSE_FROM gcq_loaders)
foreach(t npy npz png jpeg idx cifar shapes_h5 checkpoint episodes config seeds)
  add_custom_command(TARGET fuzz_gcq POST_BUILD
    COMMAND ${CMAKE_COMMAND} -E create_symlink fuzz_gcq ${CMAKE_CURRENT_BINARY_DIR}/fuzz_${t})
endforeach()
