//! A library that claims to be a sagnac plugin of a future ABI version: the host must refuse it
//! after reading the version, without calling anything else.

/// An ABI version no sagnac speaks.
#[unsafe(no_mangle)]
pub extern "C" fn sagnac_plugin_abi_version() -> u32 {
    999
}

/// Never called by a host of another ABI version; aborts if it is.
#[unsafe(no_mangle)]
pub extern "C" fn sagnac_plugin_register(_host_abi_version: u32) -> *const u8 {
    std::process::abort()
}
