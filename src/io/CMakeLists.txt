specstream_add_module(io
  SOURCES point_stream.cpp ply_reader.cpp text_readers.cpp writers.cpp
          las_reader.cpp las_writer.cpp ptx_reader.cpp store_writer.cpp
  DEPENDS core store)
