cmake_minimum_required(VERSION 3.22)
project(hairlook_renderer CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

set(SHADER_SRC ${CMAKE_CURRENT_SOURCE_DIR}/../shaders)

find_package(Vulkan REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
# Debian 12's OpenImageIOConfig.cmake names include paths its package does not ship (opencv4): use pkg-config.
option(HAIRLOOK_WITH_OIIO "Write EXR with OpenImageIO (off: raw channels, for machines without it)" ON)
if(HAIRLOOK_WITH_OIIO)
  find_package(PkgConfig REQUIRED)
  pkg_check_modules(OIIO REQUIRED IMPORTED_TARGET OpenImageIO)
endif()
find_program(GLSLANG glslangValidator REQUIRED)

# Shaders: one entry point per file, compiled to SPIR-V at build time; every include is a dependency.
set(SHADERS opaque_primary.rgen hair_primary.rgen pathtrace.rgen pathtrace_wave.rgen sky.rmiss shadow.rmiss mesh.rchit hair.rchit
            round_cone.rint lss_probe.comp hair_geometry.comp skin_hair.comp bsdf_probe.comp env_probe.comp hair_rect.comp
            wave_scan.comp wave_scatter.comp wave_resolve.comp adaptive_check.comp)
file(GLOB SHADER_INCLUDES ${SHADER_SRC}/*.glsl ${SHADER_SRC}/*.h)
set(SPV_FILES)
foreach(s ${SHADERS})
  set(spv ${CMAKE_CURRENT_BINARY_DIR}/shaders/${s}.spv)
  add_custom_command(
    OUTPUT ${spv}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${CMAKE_CURRENT_BINARY_DIR}/shaders
    COMMAND ${GLSLANG} --target-env vulkan1.2 -I${SHADER_SRC} -o ${spv} ${SHADER_SRC}/${s}
    DEPENDS ${SHADER_SRC}/${s} ${SHADER_INCLUDES}
    COMMENT "glslang ${s}"
    VERBATIM)
  list(APPEND SPV_FILES ${spv})
endforeach()
add_custom_target(shaders ALL DEPENDS ${SPV_FILES})

add_executable(hairpt src/main.cpp src/vk_context.cpp src/scene.cpp src/accel.cpp src/renderer.cpp src/output.cpp
                      src/probes.cpp src/compute.cpp src/limits.cpp src/vma.cpp src/layouts.cpp src/lighting.cpp)
target_compile_options(hairpt PRIVATE -Wall -Wextra -Wno-missing-field-initializers)
# AMD's Vulkan Memory Allocator (one header, vendored; its implementation is src/vma.cpp): a system include, so
# that the header's own warnings stay out of hairpt's.
target_include_directories(hairpt SYSTEM PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/third_party/vma)
target_link_libraries(hairpt PRIVATE Vulkan::Vulkan nlohmann_json::nlohmann_json)
if(HAIRLOOK_WITH_OIIO)
  target_compile_definitions(hairpt PRIVATE HAIRLOOK_WITH_OIIO=1)
  target_link_libraries(hairpt PRIVATE PkgConfig::OIIO)
endif()
add_dependencies(hairpt shaders)

# libhairlook_order: the SAH count-median BVH input order for prepare (service/hairlook/bvh_order.py, ctypes).
# No dependencies, so it is built by the portable build too. No fused multiply-add: the order must be the
# numpy reference's bit for bit.
add_library(hairlook_order SHARED src/bvh_order.cpp)
set_target_properties(hairlook_order PROPERTIES CXX_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON)
target_compile_options(hairlook_order PRIVATE -Wall -Wextra -ffp-contract=off)
find_package(Threads REQUIRED)
target_link_libraries(hairlook_order PRIVATE Threads::Threads)
