specstream_add_module(geom SOURCES miniball.cpp DEPENDS core)
