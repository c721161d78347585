specstream_add_module(bsp SOURCES bsp_tree.cpp block_tree.cpp out_of_core.cpp DEPENDS core geom store)
