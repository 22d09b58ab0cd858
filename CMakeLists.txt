# distmap's compiled kernels: one nanobind extension next to each layer that uses it.
# Built at install time by setup.py's build_ext (uv sync, pip install ., pip wheel .).
cmake_minimum_required(VERSION 3.18...3.31)
project(distmap_kernels LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)
# nanobind ships its CMake package inside the Python package; setup.py passes
# nanobind_DIR, and a hand-run configure asks the interpreter.
if(NOT nanobind_DIR)
  execute_process(
    COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
    OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_DIR)
endif()
find_package(nanobind CONFIG REQUIRED)
find_package(OpenMP REQUIRED COMPONENTS CXX)

# distmap_extension(NAME DESTINATION SOURCES...): a module `NAME` installed into the
# package folder DESTINATION (relative to the wheel's root, e.g. distmap/formats).
# No -ffast-math anywhere: background values and clamps rely on IEEE inf and NaN rules.
function(distmap_extension name destination)
  nanobind_add_module(${name} NB_STATIC NOMINSIZE ${ARGN})
  target_link_libraries(${name} PRIVATE OpenMP::OpenMP_CXX)
  target_include_directories(${name} PRIVATE "${PROJECT_SOURCE_DIR}/_cpp")
  target_compile_options(${name} PRIVATE -O3 -fno-math-errno)
  install(TARGETS ${name} LIBRARY DESTINATION ${destination})
endfunction()

# Each layer's sources sit in a `_cpp` folder beside its Python (never shipped as files).
foreach(dir _cpp formats/_cpp render/_cpp converters/_kernels/_cpp_mesh converters/_kernels/_cpp_grid
    levelset/_cpp levelset/_cpp_mesh levelset/_cpp_filter levelset/_cpp_ops)
  if(EXISTS "${PROJECT_SOURCE_DIR}/${dir}/CMakeLists.txt")
    add_subdirectory(${dir})
  endif()
endforeach()
