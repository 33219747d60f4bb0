//! std layer over `engine-core`: frame decoding, files, threads, the CLI.
