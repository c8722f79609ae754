# Every global symbol a generated module defines must carry its prefix, so
# that several modules link into one firmware.
#
#   cmake -DNM=<nm> -DLIB=<library or object> -DPREFIX=<prefix> -P check_symbols.cmake
foreach(var NM LIB PREFIX)
    if(NOT DEFINED ${var})
        message(FATAL_ERROR "check_symbols.cmake needs -D${var}=...")
    endif()
endforeach()

execute_process(COMMAND "${NM}" -g --defined-only "${LIB}"
                OUTPUT_VARIABLE out ERROR_VARIABLE err RESULT_VARIABLE rc)
if(NOT rc EQUAL 0)
    message(FATAL_ERROR "${NM} failed on ${LIB}: ${err}")
endif()

string(REPLACE "\n" ";" lines "${out}")
set(good 0)
set(bad "")
foreach(line IN LISTS lines)
    # "<address> <type> <name>"; defined globals have an upper-case type
    if(line MATCHES "^[0-9a-fA-F]+ ([A-Z]) (.+)$")
        set(name "${CMAKE_MATCH_2}")
        string(LENGTH "${PREFIX}_" plen)
        string(SUBSTRING "${name}" 0 ${plen} head)
        if(head STREQUAL "${PREFIX}_")
            math(EXPR good "${good} + 1")
        else()
            list(APPEND bad "${CMAKE_MATCH_1} ${name}")
        endif()
    endif()
endforeach()

if(bad)
    string(REPLACE ";" "\n  " bad "${bad}")
    message(FATAL_ERROR "global symbols without the prefix '${PREFIX}_' in ${LIB}:\n  ${bad}")
endif()
if(good EQUAL 0)
    message(FATAL_ERROR "no global symbol found in ${LIB}")
endif()
message(STATUS "symbols: all ${good} global symbols of ${LIB} start with '${PREFIX}_'")
