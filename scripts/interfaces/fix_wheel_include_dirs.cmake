# Passed as -DCMAKE_PROJECT_INCLUDE by scripts/build_interfaces.sh: the ros-jazzy-* wheels'
# <pkg>__rosidl_generator_py export targets name the Python and NumPy include directories of the
# machine that built the wheels (/opt/python/cp311-cp311/...), which CMake rejects at generate time
# ("includes non-existent path"). At the end of configuring, each imported target's non-existent
# include directory is replaced by this build's Python3 / NumPy one, or dropped. The installed
# wheels' files are left as they are.
cmake_minimum_required(VERSION 3.19)

function(_pgo_fix_wheel_include_dirs)
  get_property(_targets DIRECTORY "${CMAKE_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_fixed "")
    set(_changed FALSE)
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^\\$<" OR NOT IS_ABSOLUTE "${_dir}" OR EXISTS "${_dir}")
        list(APPEND _fixed "${_dir}")
        continue()
      endif()
      set(_changed TRUE)
      if(_dir MATCHES "/include/python3\\.[0-9]+$")
        list(APPEND _fixed ${Python3_INCLUDE_DIRS})
      elseif(_dir MATCHES "/numpy/(_core|core)/include$")
        list(APPEND _fixed ${Python3_NumPy_INCLUDE_DIRS})
      endif()
    endforeach()
    if(_changed)
      list(REMOVE_DUPLICATES _fixed)
      message(STATUS "${_target}: non-existent include directories replaced: ${_fixed}")
      set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
    endif()
  endforeach()
endfunction()

cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL _pgo_fix_wheel_include_dirs)
