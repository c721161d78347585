specstream_add_module(layout SOURCES layout.cpp neighbours.cpp merge.cpp DEPENDS core geom bsp)
