# Compiler flags of the generated C: the one place they are written down.
#
# Read by msd_casadi.codegen (compile_host, compile_firmware, STRICT_FLAGS,
# M4F_FLAGS, run_qemu, and generate(), which writes them into a module's
# CMakeLists.txt and <prefix>.mk) and include()d by this folder's
# CMakeLists.txt and cmake/arm-none-eabi-cortex-m4f.cmake.  Python reads only lines of
# the form set(MSD_NAME flag flag ...) on one line, flags separated by
# spaces, no quotes; keep it that way.

# every generated file builds with these, without any -Wno- flag
set(MSD_STD_FLAGS -std=c99)
set(MSD_WARNINGS -Wall -Wextra -Wpedantic -Werror)
# float modules also: no silent double arithmetic
set(MSD_FLOAT_WARNINGS -Wdouble-promotion)

# Cortex-M4F with the single-precision FPU, hard-float ABI.  -ffp-contract=fast:
# a*b + c as one VFMA.F32 in the float build (the FPU has no double, so the
# software double build is unchanged and stays bit-identical); codegen/README.md
set(MSD_M4F_FLAGS -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard -ffp-contract=fast)
# firmware objects, and the replay firmware's link (newlib semihosting)
set(MSD_FIRMWARE_FLAGS -ffunction-sections -fdata-sections)
set(MSD_FIRMWARE_DEFINES MSD_FIRMWARE MSD_COUNT_INSTRUCTIONS)
set(MSD_FIRMWARE_LINK_FLAGS -nostartfiles --specs=nano.specs --specs=rdimon.specs -u _printf_float -Wl,--gc-sections)
# QEMU's mps2-an386 board, semihosting, exact instruction counts
set(MSD_QEMU_ARGS -M mps2-an386 -nographic -monitor none -serial none -semihosting-config enable=on,target=native -icount shift=0)

# host builds with MSD_SANITIZE (float-cast-overflow: part of clang's
# "undefined", not of gcc's)
set(MSD_SANITIZE_FLAGS -fsanitize=address,undefined,float-cast-overflow -fno-sanitize-recover=all)
# the libFuzzer target (clang), on top of the harness's own checks
set(MSD_LIBFUZZER_FLAGS -fsanitize=fuzzer,address,undefined,float-cast-overflow -fno-sanitize-recover=all)
