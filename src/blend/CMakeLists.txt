specstream_add_module(blend SOURCES blend.cpp patch_blender.cpp stencil.cpp DEPENDS core geom sda)
# The patch blender's square roots: without errno, std::sqrt of a vector lane is the square root
# instruction alone (the same correctly rounded result), and four of them one vector instruction.
set_source_files_properties(patch_blender.cpp PROPERTIES COMPILE_OPTIONS -fno-math-errno)
