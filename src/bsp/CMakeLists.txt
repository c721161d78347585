specstream_add_module(bsp SOURCES bsp_tree.cpp DEPENDS core geom)
