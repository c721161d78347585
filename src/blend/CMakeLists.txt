specstream_add_module(blend SOURCES blend.cpp DEPENDS core geom sda)
