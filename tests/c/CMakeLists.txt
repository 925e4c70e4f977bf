# C/C++ tests of the installed csflow package (run by .ci/capi.sh):
#   cmake -S tests/c -B build/tests-c -DCMAKE_PREFIX_PATH=PREFIX && cmake --build build/tests-c
#   ctest --test-dir build/tests-c --output-on-failure
cmake_minimum_required(VERSION 3.16)
project(csflow_capi_tests LANGUAGES C CXX)

find_package(csflow 0.1 REQUIRED)

add_executable(capi_bad_input bad_input.c)
set_target_properties(capi_bad_input PROPERTIES C_STANDARD 11 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(capi_bad_input PRIVATE -Wall -Wextra -Werror)
target_link_libraries(capi_bad_input PRIVATE csflow::shared m)

find_package(Threads REQUIRED)
add_executable(capi_hardening hardening.c)
set_target_properties(capi_hardening PROPERTIES C_STANDARD 11 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_definitions(capi_hardening PRIVATE _POSIX_C_SOURCE=200809L)
target_compile_options(capi_hardening PRIVATE -Wall -Wextra -Werror)
target_link_libraries(capi_hardening PRIVATE csflow::shared Threads::Threads)

add_executable(capi_wrapper wrapper.cpp)
set_target_properties(capi_wrapper PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON CXX_EXTENSIONS OFF)
target_compile_options(capi_wrapper PRIVATE -Wall -Wextra -Werror -Wpedantic)
target_link_libraries(capi_wrapper PRIVATE csflow::csflow)

enable_testing()
add_test(NAME capi_bad_input COMMAND capi_bad_input)
add_test(NAME capi_hardening COMMAND capi_hardening)
add_test(NAME capi_wrapper COMMAND capi_wrapper)
