# C11 example: optical flow of two frames with the installed csflow package.
#   cmake -S c_examples/c -B build/example-c -DCMAKE_PREFIX_PATH=/opt/csflow
#   cmake --build build/example-c
#   build/example-c/csflow_flow_c examples/frame1.png examples/frame2.png out.flo
# -DCSFLOW_EXAMPLE_STATIC=ON links libcsflow.a instead of libcsflow.so.
cmake_minimum_required(VERSION 3.16)
project(csflow_example_c LANGUAGES C)

option(CSFLOW_EXAMPLE_STATIC "link csflow statically" OFF)
set(csflow_USE_STATIC ${CSFLOW_EXAMPLE_STATIC})
find_package(csflow 0.1 REQUIRED)

add_executable(csflow_flow_c flow.c)
set_target_properties(csflow_flow_c PROPERTIES C_STANDARD 11 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(csflow_flow_c PRIVATE -Wall -Wextra -Werror)
endif()
target_link_libraries(csflow_flow_c PRIVATE csflow::csflow)

# Streaming example: csflow_stream_c DIR [-o OUTDIR] [--iters N] [--deadline-ms MS] [--warm-start] ...
add_executable(csflow_stream_c stream.c)
set_target_properties(csflow_stream_c PROPERTIES C_STANDARD 11 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(csflow_stream_c PRIVATE -Wall -Wextra -Werror)
endif()
target_link_libraries(csflow_stream_c PRIVATE csflow::csflow)
