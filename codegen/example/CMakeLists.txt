# A firmware-style consumer of a generated module, in C and in C++: the
# integration layer estimator_task.c (the estimator in the sampling ISR, a
# lock-free snapshot for the main loop) and main.c, which checks it on the
# package's test vectors (example_c, example_cxx); on bare metal also
# example_board, the same layer under a real sampling interrupt (SysTick,
# board_cortex_m.c).  codegen/README.md walks through it.
#
# The module by add_subdirectory (EXAMPLE_MODULE_DIR, the folder written by
# msd-casadi codegen) or, without it, by find_package(msd) of an installed
# module (CMAKE_PREFIX_PATH).  Host:
#   cmake -S codegen/example -B build-ex -DEXAMPLE_MODULE_DIR=$PWD/mod_d
#   build-ex/example_c vec.txt 1e-12 && build-ex/example_cxx vec.txt 1e-12
# Cortex-M4F under QEMU (the vector file compiled in, read through semihosting):
#   cmake -S codegen/example -B build-ex-fw -DEXAMPLE_MODULE_DIR=$PWD/mod_f \
#         -DCMAKE_TOOLCHAIN_FILE=msd_casadi/codegen/harness/cmake/arm-none-eabi-cortex-m4f.cmake \
#         -DEXAMPLE_VECTORS=$PWD/vec.txt -DEXAMPLE_TOLERANCE=5e-3
cmake_minimum_required(VERSION 3.16)
project(msd_example LANGUAGES C CXX)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
    set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type (default -O2 -g)" FORCE)
endif()

set(EXAMPLE_MODULE_DIR "" CACHE PATH "Folder of a generated module (empty: find_package(msd))")
if(EXAMPLE_MODULE_DIR)
    add_subdirectory("${EXAMPLE_MODULE_DIR}" msd)
else()
    find_package(msd CONFIG REQUIRED)
endif()
message(STATUS "msd module: ${MSD_PRECISION}, description hash ${MSD_DESCRIPTION_HASH}")

set(warnings -Wall -Wextra -Wpedantic -Werror)    # the example's own (a firmware chooses its own)
add_executable(example_c main.c estimator_task.c)
target_link_libraries(example_c PRIVATE msd::module)
set_target_properties(example_c PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)

add_executable(example_cxx example.cpp)
target_link_libraries(example_cxx PRIVATE msd::module)
set_target_properties(example_cxx PROPERTIES CXX_STANDARD 11 CXX_STANDARD_REQUIRED ON
                                             CXX_EXTENSIONS OFF)
foreach(prog example_c example_cxx)
    target_compile_options(${prog} PRIVATE ${warnings})
    if(UNIX)
        target_link_libraries(${prog} PRIVATE m)
    endif()
endforeach()

if(CMAKE_SYSTEM_NAME STREQUAL "Generic")
    # bare metal (the toolchain file): the board's start-up code and linker
    # script; by default those of msd_casadi's QEMU board (mps2-an386), with
    # newlib's semihosting for stdio and the vector file
    if(NOT MSD_HARNESS_DIR)     # set by msd_casadi's toolchain file
        message(FATAL_ERROR "bare metal: pass -DMSD_HARNESS_DIR=<msd_casadi.codegen.harness_dir()> "
                            "(its firmware/ start-up and flags.cmake)")
    endif()
    include("${MSD_HARNESS_DIR}/flags.cmake")   # MSD_FIRMWARE_FLAGS, MSD_FIRMWARE_LINK_FLAGS
    set(EXAMPLE_BOARD_DIR "${MSD_HARNESS_DIR}/firmware" CACHE PATH
        "Folder of the board's startup.c and mps2_an386.ld")
    set(EXAMPLE_VECTORS "" CACHE FILEPATH "Vector file, read at run time through semihosting")
    set(EXAMPLE_TOLERANCE "1e-12" CACHE STRING "Largest relative difference the check accepts")
    if(NOT EXAMPLE_VECTORS)
        message(FATAL_ERROR "bare metal: pass -DEXAMPLE_VECTORS=<write_vectors file>")
    endif()
    foreach(prog example_c example_cxx)
        target_sources(${prog} PRIVATE "${EXAMPLE_BOARD_DIR}/startup.c")
        target_compile_options(${prog} PRIVATE ${MSD_FIRMWARE_FLAGS})
        target_compile_definitions(${prog} PRIVATE "EXAMPLE_VECTORS=\"${EXAMPLE_VECTORS}\""
                                   "EXAMPLE_TOLERANCE=${EXAMPLE_TOLERANCE}")
        target_link_options(${prog} PRIVATE "-T${EXAMPLE_BOARD_DIR}/mps2_an386.ld"
                            ${MSD_FIRMWARE_LINK_FLAGS})
        target_link_libraries(${prog} PRIVATE m)
        set_target_properties(${prog} PROPERTIES SUFFIX ".elf")
    endforeach()
    target_compile_options(example_cxx PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-fno-exceptions>
                           $<$<COMPILE_LANGUAGE:CXX>:-fno-rtti>)

    # the example with a real sampling interrupt: its own board file (vector
    # table, reset, FPU, SysTick), the same linker script
    add_executable(example_board board_main.c board_cortex_m.c estimator_task.c)
    target_link_libraries(example_board PRIVATE msd::module m)
    set_target_properties(example_board PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON
                                                   C_EXTENSIONS OFF SUFFIX ".elf")
    target_compile_options(example_board PRIVATE ${warnings} ${MSD_FIRMWARE_FLAGS})
    target_compile_definitions(example_board PRIVATE "EXAMPLE_VECTORS=\"${EXAMPLE_VECTORS}\"")
    target_link_options(example_board PRIVATE "-T${EXAMPLE_BOARD_DIR}/mps2_an386.ld"
                        ${MSD_FIRMWARE_LINK_FLAGS})
endif()
