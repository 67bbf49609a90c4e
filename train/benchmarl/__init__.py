"""BenchMARL's algorithms on the native TorchRL env: ``formation-marl train benchmarl`` (the ``[benchmarl]`` extra)."""
