specstream_add_module(io
  SOURCES point_stream.cpp ply_reader.cpp text_readers.cpp writers.cpp
  DEPENDS core)
