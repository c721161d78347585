specstream_add_module(normals
  SOURCES knn.cpp normals.cpp out_of_core.cpp
  DEPENDS core geom io store bsp
  PUBLIC_LIBS TBB::tbb Eigen3::Eigen)
