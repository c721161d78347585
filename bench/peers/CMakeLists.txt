# Peer benchmark driver: a separate CMake project, never part of the default build or CI.
# Configured by scripts/bench-peers.sh.
cmake_minimum_required(VERSION 3.20)
project(specstream_peers CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
find_package(CGAL REQUIRED)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(TBB REQUIRED)
add_executable(cgal_peer cgal_peer.cpp)
target_link_libraries(cgal_peer PRIVATE CGAL::CGAL Eigen3::Eigen TBB::tbb)
target_compile_definitions(cgal_peer PRIVATE CGAL_EIGEN3_ENABLED CGAL_LINKED_WITH_TBB)
target_compile_options(cgal_peer PRIVATE -Wall -Wextra)

# PCL (Debian libpcl-dev): only the libraries the driver uses, found directly. Debian's
# PCLConfig.cmake looks for VTK for any component and fails on its missing imported targets, and
# the driver needs no visualisation. Optional, so the CGAL driver builds where PCL is absent.
find_path(PCL_INCLUDE_DIR pcl/point_types.h PATH_SUFFIXES pcl-1.13 pcl-1.12 pcl-1.11)
set(pcl_libs)
foreach(c common search kdtree surface filters)
  find_library(PCL_${c}_LIBRARY pcl_${c})
  list(APPEND pcl_libs ${PCL_${c}_LIBRARY})
endforeach()
find_path(FLANN_INCLUDE_DIR flann/flann.hpp)
find_library(FLANN_CPP_LIBRARY flann_cpp)
find_package(Boost)
find_package(OpenMP)
if(PCL_INCLUDE_DIR AND PCL_common_LIBRARY AND PCL_surface_LIBRARY AND PCL_filters_LIBRARY
   AND FLANN_INCLUDE_DIR AND FLANN_CPP_LIBRARY)
  add_executable(pcl_peer pcl_peer.cpp)
  target_include_directories(pcl_peer PRIVATE ${PCL_INCLUDE_DIR} ${FLANN_INCLUDE_DIR})
  target_link_libraries(pcl_peer PRIVATE ${pcl_libs} ${FLANN_CPP_LIBRARY} Eigen3::Eigen
                        Boost::headers)
  if(OpenMP_CXX_FOUND)
    target_link_libraries(pcl_peer PRIVATE OpenMP::OpenMP_CXX)
  endif()
  target_compile_options(pcl_peer PRIVATE -Wall -Wextra -Wno-deprecated-declarations)
else()
  message(STATUS "PCL not found: pcl_peer is not built")
endif()
