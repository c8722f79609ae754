"""Static-memory C for firmware, generated from the estimator's (and the
controller's) CasADi Functions, and the helpers that build and run it."""

from ._build import (
    FLOAT_WARNINGS,
    M4F_FLAGS,
    STRICT_FLAGS,
    compile_firmware,
    compile_host,
    compiler_flags,
    harness_dir,
    host_compiler,
    run_qemu,
    toolchain_missing,
)
from ._controller import controller_kernels, controller_sizes, reference_segment_function
from ._generate import GeneratedModule, generate
from ._kernels import kernel_sources
from ._loops import (
    BlockSolve,
    CarriageAccumulate,
    CarriageAdvance,
    LevelRebuild,
    RowAccumulate,
    RowsLoop,
    chain_block,
)
from ._monitor import generate_monitor
from ._options import CodegenOptions
from ._vectors import write_controller_vectors, write_vectors

__all__ = [
    "FLOAT_WARNINGS",
    "M4F_FLAGS",
    "STRICT_FLAGS",
    "compile_firmware",
    "compile_host",
    "compiler_flags",
    "harness_dir",
    "host_compiler",
    "run_qemu",
    "toolchain_missing",
    "controller_kernels",
    "controller_sizes",
    "reference_segment_function",
    "write_controller_vectors",
    "CodegenOptions",
    "GeneratedModule",
    "generate",
    "generate_monitor",
    "kernel_sources",
    "write_vectors",
    "BlockSolve",
    "CarriageAccumulate",
    "CarriageAdvance",
    "LevelRebuild",
    "RowAccumulate",
    "RowsLoop",
    "chain_block",
]
