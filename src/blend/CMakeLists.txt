specstream_add_module(blend SOURCES blend.cpp stencil.cpp DEPENDS core geom sda)
