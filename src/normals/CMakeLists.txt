# May be reached twice (from src/io until the top-level module list names it): add it once.
if(TARGET specstream_normals)
  return()
endif()
specstream_add_module(normals
  SOURCES knn.cpp normals.cpp
  DEPENDS core geom
  PUBLIC_LIBS TBB::tbb Eigen3::Eigen)
