# Per-patch resampling stages (no dependency on the pipeline, so the out-of-core engine can
# drive them), and the in-memory driver over a SpectralModel in its own library.
specstream_add_module(resample SOURCES resample.cpp baselines.cpp
  DEPENDS core geom sda spectral blend PRIVATE_LIBS TBB::tbb)
specstream_add_module(resample_model SOURCES model_resampler.cpp job_resampler.cpp
  DEPENDS resample pipeline layout store io PRIVATE_LIBS TBB::tbb)
