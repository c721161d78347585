specstream_add_module(normals
  SOURCES knn.cpp normals.cpp
  DEPENDS core geom
  PUBLIC_LIBS TBB::tbb Eigen3::Eigen)
