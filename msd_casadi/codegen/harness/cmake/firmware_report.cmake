# Flash, RAM and worst stack of a generated module on the target.
#
#   cmake -DSIZE=<size> -DNM=<nm> -DLIB=<module library> -DPROBE=<probe library>
#         -DOBJDIR=<folder of the module's objects> -DPREFIX=<prefix>
#         [-DPRECISION=float] [-DFLASH_LIMIT=bytes] [-DRAM_LIMIT=bytes]
#         -P firmware_report.cmake
#
# flash  text + data of the estimator objects (all but *_controller*;
#        controller_flash: the controller objects) (arm-none-eabi-size; helpers of
#        libgcc/newlib such as memcpy, memset and, for double, the software
#        double routines are not included: they are listed as undefined)
# state  sizeof(<prefix>_estimator_t), read with nm -S from the probe object
#        (a const array of that size compiled for the target)
# stack  the deepest path from <prefix>_estimator_update through the call
#        graph written by -fcallgraph-info=su (.ci files), frame sizes from
#        -fstack-usage; without .ci files an upper bound: the update frame
#        plus every other frame of the module
# ram    state + stack
#
# Prints one line "firmware_report key=value ..." and fails when a limit
# is exceeded, or (float modules) when a double-precision helper is used.
foreach(var SIZE NM LIB PROBE OBJDIR PREFIX)
    if(NOT DEFINED ${var})
        message(FATAL_ERROR "firmware_report.cmake needs -D${var}=...")
    endif()
endforeach()

# ---------------------------------------------------------------- flash
execute_process(COMMAND "${SIZE}" -t "${LIB}" OUTPUT_VARIABLE size_out RESULT_VARIABLE rc)
if(NOT rc EQUAL 0)
    message(FATAL_ERROR "${SIZE} failed on ${LIB}")
endif()
message("${size_out}")
if(NOT size_out MATCHES "([0-9]+)[ \t]+([0-9]+)[ \t]+([0-9]+)[ \t]+[0-9]+[ \t]+[0-9a-fA-F]+[ \t]+\\(TOTALS\\)")
    message(FATAL_ERROR "no TOTALS line in the output of ${SIZE} -t")
endif()
set(bss ${CMAKE_MATCH_3})
# the estimator's flash: every object but the controller's (a firmware that
# links only the estimator drops those with --gc-sections)
set(text 0)
set(data 0)
set(ctrl_flash 0)
string(REPLACE "\n" ";" size_lines "${size_out}")
foreach(line IN LISTS size_lines)
    if(line MATCHES "^[ \t]*([0-9]+)[ \t]+([0-9]+)[ \t]+([0-9]+)[ \t]+[0-9]+[ \t]+[0-9a-fA-F]+[ \t]+(.*)$")
        set(o_text ${CMAKE_MATCH_1})      # MATCHES below resets CMAKE_MATCH_*
        set(o_data ${CMAKE_MATCH_2})
        set(o_name "${CMAKE_MATCH_4}")
        if(o_name MATCHES "TOTALS")
        elseif(o_name MATCHES "_controller")
            math(EXPR ctrl_flash "${ctrl_flash} + ${o_text} + ${o_data}")
        else()
            math(EXPR text "${text} + ${o_text}")
            math(EXPR data "${data} + ${o_data}")
        endif()
    endif()
endforeach()
math(EXPR flash "${text} + ${data}")

# ---------------------------------------------------------------- state
execute_process(COMMAND "${NM}" -S --defined-only "${PROBE}" OUTPUT_VARIABLE nm_out RESULT_VARIABLE rc)
if(NOT rc EQUAL 0 OR NOT nm_out MATCHES "[0-9a-fA-F]+ ([0-9a-fA-F]+) [A-Za-z] ${PREFIX}_sizeof_probe")
    message(FATAL_ERROR "cannot read the size of ${PREFIX}_sizeof_probe from ${PROBE}")
endif()
math(EXPR state "0x${CMAKE_MATCH_1}")

# ---------------------------------------------------------------- stack
file(GLOB_RECURSE ci_files "${OBJDIR}/*.ci")
file(GLOB_RECURSE su_files "${OBJDIR}/*.su")
set(root "${PREFIX}_estimator_update")
set(stack "")
set(path "")
set(method "")

# frame sizes by function title, from the .ci nodes (or the .su lines)
function(_frame title bytes)
    string(MAKE_C_IDENTIFIER "${title}" id)
    set(B_${id} ${bytes} PARENT_SCOPE)
endfunction()

# deepest stack from a node: its frame plus the deepest callee
function(_deepest id depth out_bytes out_path)
    if(depth GREATER 64)
        message(FATAL_ERROR "call graph deeper than 64 (recursion?) at ${N_${id}}")
    endif()
    set(best 0)
    set(best_path "")
    math(EXPR next "${depth} + 1")
    foreach(child IN LISTS E_${id})
        _deepest(${child} ${next} b p)
        if(b GREATER best)
            set(best ${b})
            set(best_path "${p}")
        endif()
    endforeach()
    set(own 0)
    if(DEFINED B_${id})
        set(own ${B_${id}})
    endif()
    math(EXPR total "${own} + ${best}")
    if(best_path)
        set(${out_path} "${N_${id}}(${own})>${best_path}" PARENT_SCOPE)
    else()
        set(${out_path} "${N_${id}}(${own})" PARENT_SCOPE)
    endif()
    set(${out_bytes} ${total} PARENT_SCOPE)
endfunction()

if(ci_files)
    set(method "callgraph")
    foreach(ci IN LISTS ci_files)
        file(STRINGS "${ci}" lines)
        foreach(line IN LISTS lines)
            if(line MATCHES "^node: { title: \"([^\"]*)\" label: \"([^\"]*)\"")
                set(title "${CMAKE_MATCH_1}")
                set(label "${CMAKE_MATCH_2}")
                string(MAKE_C_IDENTIFIER "${title}" id)
                string(REGEX REPLACE "^.*:" "" short "${title}")
                set(N_${id} "${short}")
                if(label MATCHES "([0-9]+) bytes \\(([a-z,]+)\\)")
                    set(B_${id} ${CMAKE_MATCH_1})
                    if(NOT CMAKE_MATCH_2 STREQUAL "static")
                        message(WARNING "${short}: stack usage is ${CMAKE_MATCH_2}")
                    endif()
                endif()
            elseif(line MATCHES "^edge: { sourcename: \"([^\"]*)\" targetname: \"([^\"]*)\"")
                string(MAKE_C_IDENTIFIER "${CMAKE_MATCH_1}" src)
                string(MAKE_C_IDENTIFIER "${CMAKE_MATCH_2}" dst)
                list(FIND E_${src} ${dst} seen)
                if(seen EQUAL -1)
                    list(APPEND E_${src} ${dst})
                endif()
            endif()
        endforeach()
    endforeach()
    string(MAKE_C_IDENTIFIER "${root}" root_id)
    if(NOT DEFINED B_${root_id})
        message(FATAL_ERROR "${root} not found in the call graph (${ci_files})")
    endif()
    _deepest(${root_id} 0 stack path)
elseif(su_files)
    set(method "su_upper_bound")
    set(stack 0)
    foreach(su IN LISTS su_files)
        file(STRINGS "${su}" lines)
        foreach(line IN LISTS lines)
            if(line MATCHES ":([A-Za-z_0-9]+)\t([0-9]+)\t")
                math(EXPR stack "${stack} + ${CMAKE_MATCH_2}")
            endif()
        endforeach()
    endforeach()
    set(path "sum-of-all-frames")
else()
    message(FATAL_ERROR "no .ci or .su files under ${OBJDIR}: compile with -fstack-usage")
endif()
math(EXPR ram "${state} + ${stack}")

# ------------------------------ what the module needs from libgcc / libc
execute_process(COMMAND "${NM}" -u "${LIB}" OUTPUT_VARIABLE und_out)
string(REPLACE "\n" ";" und_lines "${und_out}")
set(und "")
foreach(line IN LISTS und_lines)
    if(line MATCHES "^[ \t]*U ([A-Za-z_0-9.$]+)$")
        list(APPEND und "${CMAKE_MATCH_1}")
    endif()
endforeach()
execute_process(COMMAND "${NM}" -g --defined-only "${LIB}" OUTPUT_VARIABLE def_out)
string(REGEX MATCHALL "[0-9a-fA-F]+ [A-Z] [A-Za-z_0-9.$]+" defined "${def_out}")
foreach(entry IN LISTS defined)
    string(REGEX REPLACE "^.* " "" name "${entry}")
    list(REMOVE_ITEM und "${name}")           # calls between the module's objects
endforeach()
list(REMOVE_DUPLICATES und)
list(SORT und)
string(REPLACE ";" "," calls "${und}")

message("firmware_report prefix=${PREFIX} flash=${flash} text=${text} data=${data} bss=${bss} "
        "controller_flash=${ctrl_flash} "
        "state=${state} stack=${stack} ram=${ram} stack_method=${method} "
        "stack_path=${path} calls=${calls}")

set(failed "")
if(PRECISION STREQUAL "float")
    foreach(sym IN LISTS und)
        if(sym MATCHES "^__aeabi_(d|[fil]2d|ul2d)" OR sym MATCHES "^(sqrt|exp|log|pow|sin|cos|tan|fabs|floor|ceil|fmod|atan2?)$")
            list(APPEND failed "float module calls the double-precision helper ${sym}")
        endif()
    endforeach()
endif()
if(FLASH_LIMIT AND flash GREATER FLASH_LIMIT)
    list(APPEND failed "flash ${flash} B > limit ${FLASH_LIMIT} B")
endif()
if(RAM_LIMIT AND ram GREATER RAM_LIMIT)
    list(APPEND failed "RAM (state ${state} B + stack ${stack} B) = ${ram} B > limit ${RAM_LIMIT} B")
endif()
if(failed)
    string(REPLACE ";" "\n  " failed "${failed}")
    message(FATAL_ERROR "firmware report:\n  ${failed}")
endif()
