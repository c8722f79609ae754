# The C tests of a generated module: replay, fuzz, sanitizers, firmware.
# Package data of msd_casadi: H=$(python -c 'import msd_casadi.codegen as c; print(c.harness_dir())')
# (in a checkout: msd_casadi/codegen/harness).
#
# Host:
#   cmake -S $H -B build -DMSD_MODULE_DIR=<module folder> [-DMSD_VECTORS=<file>[;<file>...]]
#   cmake --build build -j2 && ctest --test-dir build --output-on-failure
# Firmware (Cortex-M4F, run under QEMU):
#   cmake -S $H -B build-fw -DCMAKE_TOOLCHAIN_FILE=$H/cmake/arm-none-eabi-cortex-m4f.cmake \
#         -DMSD_MODULE_DIR=<module folder> -DMSD_VECTORS=<file>
# The module is built by its own CMakeLists.txt (add_subdirectory), as a
# firmware project builds it.  See codegen/README.md for the options and the
# figures they report.
cmake_minimum_required(VERSION 3.16)
project(msd_codegen LANGUAGES C)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
    set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type (default -O2 -g)" FORCE)
endif()
# ------------------------------------------------------------ the harness
# The C test programs, the firmware start-up and the compiler flags: this folder
set(MSD_HARNESS_DIR "${CMAKE_CURRENT_SOURCE_DIR}")
# MSD_STD_FLAGS, MSD_WARNINGS, MSD_M4F_FLAGS, ...: the flags msd_casadi's own
# builds use (compile_host, compile_firmware, the module's CMakeLists.txt), from one file
include("${MSD_HARNESS_DIR}/flags.cmake")
add_compile_options(${MSD_STD_FLAGS})   # -std=c99: also no FMA contraction with gcc

# ------------------------------------------------------------ the module
set(MSD_MODULE_DIR "" CACHE PATH
    "Folder of a generated module (msd_casadi.codegen.generate or msd-casadi codegen)")
if(NOT MSD_MODULE_DIR)
    message(FATAL_ERROR
        "MSD_MODULE_DIR is not set: pass -DMSD_MODULE_DIR=<folder written by "
        "'msd-casadi codegen --dof N --out DIR' or msd_casadi.codegen.generate()>")
endif()
get_filename_component(MSD_MODULE_DIR "${MSD_MODULE_DIR}" ABSOLUTE)
file(GLOB MSD_CONFIG_HEADERS "${MSD_MODULE_DIR}/*_config.h")
list(LENGTH MSD_CONFIG_HEADERS n_config)
if(NOT n_config EQUAL 1)
    message(FATAL_ERROR "MSD_MODULE_DIR=${MSD_MODULE_DIR} must hold exactly one "
                        "<prefix>_config.h of a generated module, found ${n_config}")
endif()
get_filename_component(config_name "${MSD_CONFIG_HEADERS}" NAME)
string(REGEX REPLACE "_config\\.h$" "" MSD_PREFIX "${config_name}")

file(STRINGS "${MSD_CONFIG_HEADERS}" real_line REGEX "^typedef (float|double) ${MSD_PREFIX}_real;")
if(real_line MATCHES "^typedef (float|double) ")
    set(detected_precision "${CMAKE_MATCH_1}")
else()
    message(FATAL_ERROR "no 'typedef float|double ${MSD_PREFIX}_real;' in ${MSD_CONFIG_HEADERS}")
endif()
set(MSD_PRECISION "" CACHE STRING "float or double (default: read from <prefix>_config.h)")
if(MSD_PRECISION AND NOT MSD_PRECISION STREQUAL detected_precision)
    message(FATAL_ERROR "MSD_PRECISION=${MSD_PRECISION} but ${config_name} declares ${detected_precision}")
endif()
set(precision "${detected_precision}")

if(NOT EXISTS "${MSD_MODULE_DIR}/CMakeLists.txt")
    message(FATAL_ERROR "MSD_MODULE_DIR=${MSD_MODULE_DIR} has no CMakeLists.txt: "
                        "generate the module again with this msd_casadi")
endif()
file(GLOB MSD_MODULE_SOURCES CONFIGURE_DEPENDS "${MSD_MODULE_DIR}/*.c")
list(SORT MSD_MODULE_SOURCES)
message(STATUS "msd module: ${MSD_MODULE_DIR} (prefix ${MSD_PREFIX}, ${precision})")

# MSD_WARNINGS (flags.cmake): the test programs; MSD_MODULE_WARNINGS: the module
# (and the fuzz harness), for float also MSD_FLOAT_WARNINGS (-Wdouble-promotion:
# no silent double arithmetic)
set(MSD_MODULE_WARNINGS ${MSD_WARNINGS})
if(precision STREQUAL "float")
    list(APPEND MSD_MODULE_WARNINGS ${MSD_FLOAT_WARNINGS})
endif()

# ------------------------------------------------------------ options
option(MSD_SANITIZE "AddressSanitizer + UndefinedBehaviorSanitizer on everything" OFF)
option(MSD_LIBFUZZER "Also build fuzz_libfuzzer, the harness as a libFuzzer target (clang)" OFF)
set(MSD_VECTORS "" CACHE STRING
    "Vector file(s) from msd_casadi.codegen.write_vectors, ;-separated (relative: to the build folder)")
set(MSD_REPLAY_TOLERANCE "1e-12" CACHE STRING "Largest relative difference the replay accepts")
if(precision STREQUAL "double")
    set(exact_default ON)
else()
    set(exact_default OFF)
endif()
set(MSD_REPLAY_EXACT ${exact_default} CACHE BOOL
    "Replay passes only on matching statuses and estimates (default ON for double). A float \
module becomes ready at slightly different samples than the double Python estimator, so \
for float the replay test only has to run to completion (judge float on long records).")
set(MSD_FUZZ_SEED 1 CACHE STRING "Seed of the fuzz test")
set(MSD_FUZZ_ROUNDS 300 CACHE STRING "Rounds of the fuzz test")
set(MSD_LIBFUZZER_RUNS 20000 CACHE STRING "Inputs tried by the libfuzzer test")
set(MSD_FLASH_LIMIT 0 CACHE STRING "firmware_report fails above this many bytes of flash (0: none)")
set(MSD_RAM_LIMIT 0 CACHE STRING "firmware_report fails above this many bytes of state + stack (0: none)")

set(firmware OFF)
if(MSD_TARGET STREQUAL "cortex-m4f")
    set(firmware ON)
    if(MSD_SANITIZE OR MSD_LIBFUZZER)
        message(FATAL_ERROR "MSD_SANITIZE and MSD_LIBFUZZER are host options")
    endif()
endif()

if(MSD_SANITIZE)
    add_compile_options(${MSD_SANITIZE_FLAGS} -fno-omit-frame-pointer)
    add_link_options(${MSD_SANITIZE_FLAGS})
endif()

if(firmware)
    add_compile_options(${MSD_FIRMWARE_FLAGS})
endif()

enable_testing()

# the module's own CMake project, its warnings (MSD_MODULE_WARNINGS) as errors
string(TOUPPER "${MSD_PREFIX}" prefix_upper)
set(${prefix_upper}_STRICT_WARNINGS ON)
add_subdirectory("${MSD_MODULE_DIR}" module)
set(module ${MSD_PREFIX}_module)
if(firmware)
    include(CheckCCompilerFlag)
    check_c_compiler_flag(-fcallgraph-info=su have_callgraph_info)
    target_compile_options(${module} PRIVATE -fstack-usage)
    if(have_callgraph_info)
        target_compile_options(${module} PRIVATE -fcallgraph-info=su)
    endif()
endif()

set(libm "")
if(UNIX OR firmware)
    set(libm m)
endif()

add_test(NAME symbols COMMAND "${CMAKE_COMMAND}" -DNM=${CMAKE_NM} -DLIB=$<TARGET_FILE:${module}>
         -DPREFIX=${MSD_PREFIX} -P "${CMAKE_CURRENT_SOURCE_DIR}/cmake/check_symbols.cmake")

find_program(MSD_SIZE NAMES "${MSD_ARM_TOOLCHAIN_PREFIX}size" size)
if(MSD_SIZE)
    add_custom_target(size COMMAND "${MSD_SIZE}" -t $<TARGET_FILE:${module}>
                      DEPENDS ${module} VERBATIM
                      COMMENT "text/data/bss of the ${MSD_PREFIX} module objects")
endif()

# The C test programs use the default prefix's names.
if(NOT MSD_PREFIX STREQUAL "msd")
    message(STATUS "prefix ${MSD_PREFIX}: building the module library and the symbols test only "
                   "(the test programs are written for the prefix msd)")
    return()
endif()

set(vectors "")
foreach(v IN LISTS MSD_VECTORS)
    get_filename_component(v "${v}" ABSOLUTE BASE_DIR "${CMAKE_BINARY_DIR}")
    if(NOT EXISTS "${v}")
        message(FATAL_ERROR "MSD_VECTORS: ${v} does not exist")
    endif()
    list(APPEND vectors "${v}")
endforeach()
list(LENGTH vectors n_vectors)

# replay test of one vector file; not exact: pass once the summary is printed
function(msd_replay_test name pass_regex)
    if(NOT MSD_REPLAY_EXACT)
        set_tests_properties(${name} PROPERTIES PASS_REGULAR_EXPRESSION "${pass_regex}")
    endif()
    set_tests_properties(${name} PROPERTIES
        FAIL_REGULAR_EXPRESSION "AddressSanitizer|LeakSanitizer|runtime error:")
endfunction()

if(NOT firmware)
    # -------------------------------------------------------- host tests
    foreach(prog replay trace fuzz_estimator)
        add_executable(${prog} "${MSD_HARNESS_DIR}/${prog}.c")
        target_link_libraries(${prog} PRIVATE ${module} ${libm})
        target_compile_options(${prog} PRIVATE ${MSD_WARNINGS})
    endforeach()
    target_compile_options(fuzz_estimator PRIVATE ${MSD_MODULE_WARNINGS})

    foreach(v IN LISTS vectors)
        if(n_vectors EQUAL 1)
            set(name replay)
        else()
            get_filename_component(stem "${v}" NAME_WE)
            set(name replay_${stem})
        endif()
        add_test(NAME ${name} COMMAND replay "${v}" ${MSD_REPLAY_TOLERANCE})
        msd_replay_test(${name} "samples [0-9]+ compared [0-9]+ status_mismatches")
    endforeach()

    add_test(NAME fuzz COMMAND fuzz_estimator ${MSD_FUZZ_SEED} ${MSD_FUZZ_ROUNDS})
    set_tests_properties(fuzz PROPERTIES TIMEOUT 600)

    if(MSD_LIBFUZZER)
        if(NOT CMAKE_C_COMPILER_ID MATCHES "Clang")
            message(FATAL_ERROR "MSD_LIBFUZZER needs clang (-DCMAKE_C_COMPILER=clang), "
                                "not ${CMAKE_C_COMPILER_ID}")
        endif()
        # the module compiled again, instrumented for coverage
        add_executable(fuzz_libfuzzer "${MSD_HARNESS_DIR}/fuzz_estimator.c" ${MSD_MODULE_SOURCES})
        target_include_directories(fuzz_libfuzzer PRIVATE "${MSD_MODULE_DIR}")
        target_compile_definitions(fuzz_libfuzzer PRIVATE MSD_LIBFUZZER)
        target_compile_options(fuzz_libfuzzer PRIVATE ${MSD_MODULE_WARNINGS}
                               ${MSD_LIBFUZZER_FLAGS} -fno-omit-frame-pointer)
        target_link_options(fuzz_libfuzzer PRIVATE ${MSD_LIBFUZZER_FLAGS})
        target_link_libraries(fuzz_libfuzzer PRIVATE ${libm})
        file(MAKE_DIRECTORY "${CMAKE_CURRENT_BINARY_DIR}/libfuzzer")
        add_test(NAME libfuzzer COMMAND fuzz_libfuzzer -runs=${MSD_LIBFUZZER_RUNS} -seed=1
                 -max_len=4096 WORKING_DIRECTORY "${CMAKE_CURRENT_BINARY_DIR}/libfuzzer")
        set_tests_properties(libfuzzer PROPERTIES TIMEOUT 600)
    endif()
    return()
endif()

# ------------------------------------------------------------ firmware
set(fw_dir "${MSD_HARNESS_DIR}/firmware")
set(fw_script "${fw_dir}/mps2_an386.ld")

# sizeof(<prefix>_estimator_t) on the target, read back with nm -S
set(probe_src "${CMAKE_CURRENT_BINARY_DIR}/${MSD_PREFIX}_sizeof_probe.c")
file(WRITE "${probe_src}.in"
    "/* nm -S of this array gives sizeof(${MSD_PREFIX}_estimator_t) on the target */\n"
    "#include \"${MSD_PREFIX}_estimator.h\"\n"
    "extern const char ${MSD_PREFIX}_sizeof_probe[sizeof(${MSD_PREFIX}_estimator_t)];\n"
    "const char ${MSD_PREFIX}_sizeof_probe[sizeof(${MSD_PREFIX}_estimator_t)] = {1};\n")
configure_file("${probe_src}.in" "${probe_src}" COPYONLY)
add_library(msd_sizeof_probe STATIC "${probe_src}")
target_include_directories(msd_sizeof_probe PRIVATE "${MSD_MODULE_DIR}")
target_compile_options(msd_sizeof_probe PRIVATE ${MSD_MODULE_WARNINGS})

add_test(NAME firmware_report COMMAND "${CMAKE_COMMAND}"
         -DSIZE=${MSD_SIZE} -DNM=${CMAKE_NM} -DLIB=$<TARGET_FILE:${module}>
         -DPROBE=$<TARGET_FILE:msd_sizeof_probe>
         -DOBJDIR=${CMAKE_CURRENT_BINARY_DIR}/module/CMakeFiles/${module}.dir
         -DPREFIX=${MSD_PREFIX} -DPRECISION=${precision}
         -DFLASH_LIMIT=${MSD_FLASH_LIMIT} -DRAM_LIMIT=${MSD_RAM_LIMIT}
         -P "${CMAKE_CURRENT_SOURCE_DIR}/cmake/firmware_report.cmake")

if(n_vectors EQUAL 0)
    message(STATUS "no MSD_VECTORS: fw_replay.elf is not built")
    return()
endif()
if(n_vectors GREATER 1)
    message(WARNING "firmware mode bakes in one vector file; using ${vectors}")
    list(GET vectors 0 vectors)
endif()

add_executable(fw_replay "${MSD_HARNESS_DIR}/replay.c" "${fw_dir}/main.c" "${fw_dir}/startup.c")
set_target_properties(fw_replay PROPERTIES SUFFIX ".elf" LINK_DEPENDS "${fw_script}")
target_compile_options(fw_replay PRIVATE ${MSD_WARNINGS})
target_compile_definitions(fw_replay PRIVATE ${MSD_FIRMWARE_DEFINES}
                           "MSD_VECTORS=\"${vectors}\"" "MSD_TOLERANCE=${MSD_REPLAY_TOLERANCE}")
target_link_options(fw_replay PRIVATE "-T${fw_script}" ${MSD_FIRMWARE_LINK_FLAGS}
                    "-Wl,-Map=${CMAKE_CURRENT_BINARY_DIR}/fw_replay.map")
target_link_libraries(fw_replay PRIVATE ${module} m)

find_program(MSD_QEMU qemu-system-arm)
if(NOT MSD_QEMU)
    message(WARNING "qemu-system-arm not found (Debian/Ubuntu: apt-get install qemu-system-arm): "
                    "fw_replay.elf is built but the fw_replay test is not added")
    return()
endif()
add_test(NAME fw_replay COMMAND "${MSD_QEMU}" ${MSD_QEMU_ARGS} -kernel $<TARGET_FILE:fw_replay>)
msd_replay_test(fw_replay "firmware replay exit [01]")
set_tests_properties(fw_replay PROPERTIES TIMEOUT 600)
