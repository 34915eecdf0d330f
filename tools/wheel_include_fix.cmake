# Given as CMAKE_PROJECT_INCLUDE when building an interface package against the ROS 2 PyPI wheels.
#
# WHY: the wheels' exported CMake targets (e.g. std_msgs::std_msgs__rosidl_generator_py) list the wheel
# build machine's Python and NumPy include directories (/opt/python/cp311-cp311/...). CMake refuses to
# generate when an imported target names a directory that does not exist. At the end of configuration,
# after every find_package() has created its imported targets, this rewrites those entries to the local
# interpreter's include dirs (Python3_EXECUTABLE must be the venv's python).

if(NOT Python3_EXECUTABLE)
  message(FATAL_ERROR "wheel_include_fix.cmake: pass -DPython3_EXECUTABLE=<venv>/bin/python")
endif()

execute_process(
  COMMAND "${Python3_EXECUTABLE}" -c
    "import sysconfig, numpy; print(sysconfig.get_paths()['include'] + ';' + numpy.get_include(), end='')"
  OUTPUT_VARIABLE _wif_local
  RESULT_VARIABLE _wif_rc)
if(NOT _wif_rc EQUAL 0)
  message(FATAL_ERROR "wheel_include_fix.cmake: ${Python3_EXECUTABLE} cannot report its Python/NumPy include dirs")
endif()
list(GET _wif_local 0 WHEEL_FIX_PYTHON_INCLUDE)
list(GET _wif_local 1 WHEEL_FIX_NUMPY_INCLUDE)

# Maps one include entry to its local equivalent; entries that exist or are generator expressions stay.
function(_wheel_fix_map_entry entry out_var)
  set(result "${entry}")
  if(NOT entry MATCHES "^\\$<" AND NOT EXISTS "${entry}")
    if(entry MATCHES "numpy/(_core/|core/)?include$")
      set(result "${WHEEL_FIX_NUMPY_INCLUDE}")
    elseif(entry MATCHES "/include/python3\\.[0-9]+$")
      set(result "${WHEEL_FIX_PYTHON_INCLUDE}")
    endif()
  endif()
  set(${out_var} "${result}" PARENT_SCOPE)
endfunction()

function(_wheel_fix_directory dir)
  get_property(targets DIRECTORY "${dir}" PROPERTY IMPORTED_TARGETS)
  foreach(target IN LISTS targets)
    get_target_property(includes ${target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT includes)
      continue()
    endif()
    set(fixed "")
    foreach(entry IN LISTS includes)
      _wheel_fix_map_entry("${entry}" mapped)
      list(APPEND fixed "${mapped}")
    endforeach()
    list(REMOVE_DUPLICATES fixed)
    if(NOT fixed STREQUAL includes)
      set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${fixed}")
    endif()
  endforeach()
  get_property(subdirs DIRECTORY "${dir}" PROPERTY SUBDIRECTORIES)
  foreach(subdir IN LISTS subdirs)
    _wheel_fix_directory("${subdir}")
  endforeach()
endfunction()

function(_wheel_fix_all)
  _wheel_fix_directory("${CMAKE_SOURCE_DIR}")
endfunction()

cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL _wheel_fix_all)
