# Builds the same sources as setup.py against libtorch, for C++ users and IDEs:
#   cmake -S . -B build -DCMAKE_PREFIX_PATH="$(python -c 'import torch; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build -j
# Produces libdiffkfc_ops (load with torch.ops.load_library). CUDA kernels are added when
# DIFFKFC_WITH_CUDA=ON and a CUDA toolkit is found.
cmake_minimum_required(VERSION 3.18)
project(diffkfc LANGUAGES CXX)

option(DIFFKFC_WITH_CUDA "Build the CUDA kernels" OFF)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Torch REQUIRED)
find_package(Python3 COMPONENTS Development)
find_package(OpenMP)

file(GLOB DIFFKFC_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/csrc/*.cpp ${CMAKE_CURRENT_SOURCE_DIR}/csrc/cpu/*.cpp)

if(DIFFKFC_WITH_CUDA)
  enable_language(CUDA)
  file(GLOB DIFFKFC_CUDA_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/csrc/cuda/*.cu ${CMAKE_CURRENT_SOURCE_DIR}/csrc/cuda/*.cpp)
  list(APPEND DIFFKFC_SOURCES ${DIFFKFC_CUDA_SOURCES})
endif()

add_library(diffkfc_ops SHARED ${DIFFKFC_SOURCES})
target_include_directories(diffkfc_ops PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
target_link_libraries(diffkfc_ops PRIVATE ${TORCH_LIBRARIES})
if(Python3_Development_FOUND)
  target_link_libraries(diffkfc_ops PRIVATE Python3::Python)
endif()
if(OpenMP_CXX_FOUND)
  target_link_libraries(diffkfc_ops PRIVATE OpenMP::OpenMP_CXX)
endif()
target_compile_options(diffkfc_ops PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-O3 -fopenmp-simd>)
if(DIFFKFC_WITH_CUDA)
  target_compile_definitions(diffkfc_ops PRIVATE DIFFKFC_WITH_CUDA=1)
  find_package(CUDAToolkit REQUIRED)  # cuda.h: csrc/ops.cpp records CUDA_VERSION in its build record
  target_link_libraries(diffkfc_ops PRIVATE CUDA::cudart)
endif()
# The build record (diffkfc.ops.build_info()) of a CMake build names the torch headers'
# version; CUDA architectures and CPU level read "unknown" (setup.py records them).
