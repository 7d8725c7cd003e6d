"""The benchmarks (`ag bench NAME`): each a module with `main(argv, prog) -> int`; speed targets live here, never in tests."""
