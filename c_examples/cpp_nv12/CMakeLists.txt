# C++17 example: a stream of NV12 frames (made from two PNG frames) through the csflow.hpp wrapper.
#   cmake -S c_examples/cpp_nv12 -B build/example-nv12 -DCMAKE_PREFIX_PATH=/opt/csflow
#   cmake --build build/example-nv12
#   build/example-nv12/csflow_nv12_stream examples/frame1.png examples/frame2.png out.flo
# -DCSFLOW_EXAMPLE_STATIC=ON links libcsflow.a instead of libcsflow.so.
cmake_minimum_required(VERSION 3.16)
project(csflow_example_nv12 LANGUAGES CXX)

option(CSFLOW_EXAMPLE_STATIC "link csflow statically" OFF)
set(csflow_USE_STATIC ${CSFLOW_EXAMPLE_STATIC})
find_package(csflow 0.1 REQUIRED)

add_executable(csflow_nv12_stream nv12_stream.cpp)
set_target_properties(csflow_nv12_stream PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON CXX_EXTENSIONS OFF)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(csflow_nv12_stream PRIVATE -Wall -Wextra -Werror)
endif()
target_link_libraries(csflow_nv12_stream PRIVATE csflow::csflow)
