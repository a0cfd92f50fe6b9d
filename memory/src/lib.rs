//! Fixed-capacity memories.
#![no_std]
extern crate alloc;
