# Toolchain file: Cortex-M4F (FPv4-SP single-precision FPU, hard-float ABI)
# with the GNU Arm Embedded toolchain and newlib.  Debian/Ubuntu packages:
# gcc-arm-none-eabi libnewlib-arm-none-eabi (and qemu-system-arm to run).
#
#   H=$(python -c 'import msd_casadi.codegen as c; print(c.harness_dir())')
#   cmake -S $H -B build-fw -DCMAKE_TOOLCHAIN_FILE=$H/cmake/arm-none-eabi-cortex-m4f.cmake \
#         -DMSD_MODULE_DIR=mod_f -DMSD_VECTORS=$PWD/vectors.txt
#
# Selects the firmware mode of the harness's CMakeLists.txt (MSD_TARGET); any
# other project (a generated module's own, codegen/example) builds for the
# Cortex-M4F with it too.
set(CMAKE_SYSTEM_NAME Generic)
set(CMAKE_SYSTEM_PROCESSOR arm)

set(MSD_ARM_TOOLCHAIN_PREFIX "arm-none-eabi-" CACHE STRING
    "Prefix of the cross tools (arm-none-eabi-gcc, -size, -nm)")
set(CMAKE_C_COMPILER "${MSD_ARM_TOOLCHAIN_PREFIX}gcc")
set(CMAKE_CXX_COMPILER "${MSD_ARM_TOOLCHAIN_PREFIX}g++")     # for C++ firmware (codegen/example)
set(CMAKE_ASM_COMPILER "${MSD_ARM_TOOLCHAIN_PREFIX}gcc")

# No host-style executable can be linked before the start-up code and the
# linker script are given: check the compiler with a static library.
set(CMAKE_TRY_COMPILE_TARGET_TYPE STATIC_LIBRARY)

# The CPU flags, MSD_M4F_FLAGS, from the flags file msd_casadi's own firmware
# build uses too (harness/flags.cmake, the folder above this file's; passed on
# to CMake's try_compile projects, which read this file again)
if(NOT MSD_HARNESS_DIR)
    get_filename_component(MSD_HARNESS_DIR "${CMAKE_CURRENT_LIST_DIR}/.." ABSOLUTE)
endif()
list(APPEND CMAKE_TRY_COMPILE_PLATFORM_VARIABLES MSD_HARNESS_DIR)
include("${MSD_HARNESS_DIR}/flags.cmake")
string(REPLACE ";" " " MSD_CPU_FLAGS "${MSD_M4F_FLAGS}")
set(CMAKE_C_FLAGS_INIT "${MSD_CPU_FLAGS}")
set(CMAKE_CXX_FLAGS_INIT "${MSD_CPU_FLAGS}")

# Programs (qemu-system-arm) from the host; headers and libraries only
# from the cross toolchain.
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)

set(MSD_TARGET "cortex-m4f")
