# C++17 example: optical flow of two frames with the installed csflow package (csflow.hpp wrapper).
#   cmake -S c_examples/cpp -B build/example-cpp -DCMAKE_PREFIX_PATH=/opt/csflow
#   cmake --build build/example-cpp
#   build/example-cpp/csflow_flow_cpp examples/frame1.png examples/frame2.png out.flo
# -DCSFLOW_EXAMPLE_STATIC=ON links libcsflow.a instead of libcsflow.so.
cmake_minimum_required(VERSION 3.16)
project(csflow_example_cpp LANGUAGES CXX)

option(CSFLOW_EXAMPLE_STATIC "link csflow statically" OFF)
set(csflow_USE_STATIC ${CSFLOW_EXAMPLE_STATIC})
find_package(csflow 0.1 REQUIRED)

add_executable(csflow_flow_cpp flow.cpp)
set_target_properties(csflow_flow_cpp PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON CXX_EXTENSIONS OFF)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(csflow_flow_cpp PRIVATE -Wall -Wextra -Werror)
endif()
target_link_libraries(csflow_flow_cpp PRIVATE csflow::csflow)
