# Builds the csflow C library with cargo and installs it as a CMake / pkg-config package:
#
#   cmake -S cmake -B build/csflow -DCMAKE_BUILD_TYPE=Release
#   cmake --build build/csflow
#   cmake --install build/csflow --prefix /opt/csflow
#
# Installed layout (relocatable: the prefix can be moved as a whole):
#   include/csflow/csflow.h, include/csflow/csflow.hpp
#   lib/libcsflow.so.<ABI> (SONAME), lib/libcsflow.so -> libcsflow.so.<ABI>, lib/libcsflow.a
#   lib/cmake/csflow/csflowConfig.cmake, csflowConfigVersion.cmake
#   lib/pkgconfig/csflow.pc
#
# Consumers: find_package(csflow REQUIRED) then link csflow::csflow (shared, or static when
# csflow_USE_STATIC is ON before find_package), csflow::shared or csflow::static; C/C++ code
# includes <csflow/csflow.h> or <csflow/csflow.hpp>.
cmake_minimum_required(VERSION 3.16)

get_filename_component(CSFLOW_ROOT "${CMAKE_CURRENT_LIST_DIR}/.." ABSOLUTE)

# Version from Cargo.toml, ABI version from the generated header.
file(STRINGS "${CSFLOW_ROOT}/Cargo.toml" _csflow_version_line
     REGEX "^version *= *\"[0-9]+\\.[0-9]+\\.[0-9]+\"" LIMIT_COUNT 1)
string(REGEX MATCH "[0-9]+\\.[0-9]+\\.[0-9]+" CSFLOW_VERSION "${_csflow_version_line}")
file(STRINGS "${CSFLOW_ROOT}/include/csflow.h" _csflow_abi_line
     REGEX "^#define CSFLOW_ABI_VERSION [0-9]+$")
string(REGEX MATCH "[0-9]+$" CSFLOW_ABI_VERSION "${_csflow_abi_line}")
if(NOT CSFLOW_VERSION OR NOT CSFLOW_ABI_VERSION)
  message(FATAL_ERROR "cannot read the version from Cargo.toml or the ABI version from include/csflow.h")
endif()

project(csflow VERSION ${CSFLOW_VERSION} LANGUAGES C)

find_program(CARGO_EXECUTABLE cargo HINTS "$ENV{CARGO_HOME}/bin" "$ENV{HOME}/.cargo/bin" REQUIRED)
if(DEFINED ENV{CARGO_TARGET_DIR})
  set(_csflow_default_target_dir "$ENV{CARGO_TARGET_DIR}")
else()
  set(_csflow_default_target_dir "${CSFLOW_ROOT}/target")
endif()
set(CSFLOW_CARGO_TARGET_DIR "${_csflow_default_target_dir}" CACHE PATH
    "cargo --target-dir (the repository's target/ by default, so earlier cargo builds are reused)")
set(CSFLOW_CARGO_FLAGS "" CACHE STRING
    "extra arguments for cargo build (--no-default-features: no bundled model, see cmake/README.md)")
set(CSFLOW_CARGO_VENDOR_DIR "" CACHE PATH
    "directory made by `cargo vendor`: build offline from it instead of crates.io")

set(_csflow_out "${CSFLOW_CARGO_TARGET_DIR}/release")
set(_csflow_so "${_csflow_out}/libcsflow.so")
set(_csflow_a "${_csflow_out}/libcsflow.a")

# cargo decides itself what is up to date, so it runs on every build.
separate_arguments(_csflow_cargo_flags UNIX_COMMAND "${CSFLOW_CARGO_FLAGS}")
if(CSFLOW_CARGO_VENDOR_DIR)
  get_filename_component(_csflow_vendor "${CSFLOW_CARGO_VENDOR_DIR}" ABSOLUTE)
  if(NOT EXISTS "${_csflow_vendor}")
    message(FATAL_ERROR "CSFLOW_CARGO_VENDOR_DIR ${_csflow_vendor} does not exist (make it with `cargo vendor`)")
  endif()
  # The source replacement `cargo vendor` prints, given on the command line; --offline makes a
  # missing crate an error instead of a download attempt.
  list(APPEND _csflow_cargo_flags --offline
       --config "source.crates-io.replace-with=\"csflow-vendored\""
       --config "source.csflow-vendored.directory=\"${_csflow_vendor}\"")
endif()
add_custom_target(csflow_cargo ALL
  COMMAND "${CARGO_EXECUTABLE}" build --release --lib --locked
          --manifest-path "${CSFLOW_ROOT}/Cargo.toml"
          --target-dir "${CSFLOW_CARGO_TARGET_DIR}" ${_csflow_cargo_flags}
  BYPRODUCTS "${_csflow_so}" "${_csflow_a}"
  WORKING_DIRECTORY "${CSFLOW_ROOT}"
  COMMENT "cargo build --release --lib (libcsflow.so, libcsflow.a)"
  USES_TERMINAL
  VERBATIM)

# Native libraries the Rust static library needs (rustc --print native-static-libs on Linux).
set(CSFLOW_STATIC_DEPS "gcc_s;util;rt;pthread;m;dl;c")
list(TRANSFORM CSFLOW_STATIC_DEPS PREPEND "-l" OUTPUT_VARIABLE _csflow_static_flags)
list(JOIN _csflow_static_flags " " CSFLOW_STATIC_LIBS_PC)

set(CSFLOW_INSTALL_LIBDIR lib)
set(CSFLOW_INSTALL_INCLUDEDIR include)
set(CSFLOW_INSTALL_CMAKEDIR lib/cmake/csflow)

install(FILES "${CSFLOW_ROOT}/include/csflow.h" "${CSFLOW_ROOT}/include/csflow.hpp"
        DESTINATION "${CSFLOW_INSTALL_INCLUDEDIR}/csflow")
install(FILES "${_csflow_so}" DESTINATION "${CSFLOW_INSTALL_LIBDIR}"
        RENAME "libcsflow.so.${CSFLOW_ABI_VERSION}"
        PERMISSIONS OWNER_READ OWNER_WRITE OWNER_EXECUTE GROUP_READ GROUP_EXECUTE
                    WORLD_READ WORLD_EXECUTE)
install(CODE "
  set(_link \"\$ENV{DESTDIR}\${CMAKE_INSTALL_PREFIX}/${CSFLOW_INSTALL_LIBDIR}/libcsflow.so\")
  message(STATUS \"Installing: \${_link} -> libcsflow.so.${CSFLOW_ABI_VERSION}\")
  file(REMOVE \"\${_link}\")
  file(CREATE_LINK \"libcsflow.so.${CSFLOW_ABI_VERSION}\" \"\${_link}\" SYMBOLIC)
")
install(FILES "${_csflow_a}" DESTINATION "${CSFLOW_INSTALL_LIBDIR}")

include(CMakePackageConfigHelpers)
configure_package_config_file(
  "${CMAKE_CURRENT_LIST_DIR}/csflowConfig.cmake.in"
  "${CMAKE_CURRENT_BINARY_DIR}/csflowConfig.cmake"
  INSTALL_DESTINATION "${CSFLOW_INSTALL_CMAKEDIR}"
  PATH_VARS CSFLOW_INSTALL_LIBDIR CSFLOW_INSTALL_INCLUDEDIR)
# 0.x releases: only patch releases of the same minor are compatible.
write_basic_package_version_file(
  "${CMAKE_CURRENT_BINARY_DIR}/csflowConfigVersion.cmake"
  VERSION "${PROJECT_VERSION}"
  COMPATIBILITY SameMinorVersion)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/csflowConfig.cmake"
              "${CMAKE_CURRENT_BINARY_DIR}/csflowConfigVersion.cmake"
        DESTINATION "${CSFLOW_INSTALL_CMAKEDIR}")
configure_file("${CMAKE_CURRENT_LIST_DIR}/csflow.pc.in" "${CMAKE_CURRENT_BINARY_DIR}/csflow.pc" @ONLY)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/csflow.pc" DESTINATION "${CSFLOW_INSTALL_LIBDIR}/pkgconfig")
