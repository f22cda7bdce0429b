cmake_minimum_required(VERSION 3.18)
project(raycal_core LANGUAGES CXX)

# The C++17 core: dependency-free headers in cpp/include/raycal (embeddable on a device, no
# Python, no OpenCV) and thin nanobind modules in cpp/python. Every cpp/python/<name>.cpp is one
# Python extension module raycal.core.<name> (its NB_MODULE must be named <name>).
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
if(NOT nanobind_DIR)
  execute_process(COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
                  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_DIR)
endif()
find_package(nanobind CONFIG REQUIRED)
find_package(Threads REQUIRED)

option(RAYCAL_DEV_INPLACE "copy built modules into src/raycal/core (development)" OFF)

file(GLOB RAYCAL_MODULE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/python/*.cpp)
foreach(src ${RAYCAL_MODULE_SOURCES})
  get_filename_component(mod ${src} NAME_WE)
  nanobind_add_module(${mod} NB_STATIC ${src})
  target_include_directories(${mod} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/cpp/include)
  target_link_libraries(${mod} PRIVATE Threads::Threads)
  if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
    target_compile_options(${mod} PRIVATE -O3 -Wall -Wno-unused-parameter)
  endif()
  install(TARGETS ${mod} LIBRARY DESTINATION raycal/core)
  if(RAYCAL_DEV_INPLACE)
    add_custom_command(TARGET ${mod} POST_BUILD
      COMMAND ${CMAKE_COMMAND} -E copy $<TARGET_FILE:${mod}> ${CMAKE_CURRENT_SOURCE_DIR}/src/raycal/core/)
  endif()
endforeach()

# Header-only C++ tests of the core (no Python): cpp/tests/*.cpp, run by tests/test_cpp_core.py.
