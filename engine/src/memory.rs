//! A global allocator that keeps freed large buffers for reuse.
//!
//! A 5-hour, 200 Hz channel is a 29 MB column, and the stages of a recipe allocate and drop
//! dozens of them. glibc serves each such allocation with fresh pages from `mmap` and returns
//! them with `munmap` when freed, so every buffer pays a page fault and a zeroed page for each
//! 4 KiB it touches, and every free a TLB shootdown on the other threads: a whole rate-biased
//! recipe took 280 000 faults, about a tenth of its processor time. Here freed buffers of
//! [`LARGE`] bytes or more wait in a small cache and serve later requests of the same size
//! class, already mapped. Sizes are rounded up to classes an eighth of a power of two apart
//! (at most 12.5 % slack), so the many columns of one length, and their Arrow copies, share a
//! class. The cache holds at most [`CACHE_SLOTS`] buffers and [`CACHE_BYTES`] bytes; beyond
//! that, and for small or over-aligned allocations, this is the system allocator unchanged.
//!
//! The binary installs it with `#[global_allocator]`; so do the benches, so that they measure
//! what the command does.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::{Mutex, PoisonError};

/// Allocations from this size (bytes) go through the cache.
pub const LARGE: usize = 1 << 20;
/// Buffers kept at most.
pub const CACHE_SLOTS: usize = 48;
/// Bytes kept at most.
pub const CACHE_BYTES: usize = 1 << 30;
/// The alignment of every cached buffer (that of Arrow's buffers); requests for more bypass
/// the cache.
const CLASS_ALIGN: usize = 64;

/// The size class of a request: the smallest `m 2^e >= size` with `8 <= m < 16`.
#[must_use]
pub fn size_class(size: usize) -> usize {
    if size <= 16 {
        return size;
    }
    let e = (usize::BITS - 1 - size.leading_zeros()) - 3; // size >> e is in 8..16
    let step = 1usize << e;
    size.div_ceil(step) * step
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    addr: usize,
    class: usize,
}

#[derive(Debug)]
struct Cache {
    slots: [Slot; CACHE_SLOTS],
    len: usize,
    bytes: usize,
}

static CACHE: Mutex<Cache> = Mutex::new(Cache {
    slots: [Slot { addr: 0, class: 0 }; CACHE_SLOTS],
    len: 0,
    bytes: 0,
});

impl Cache {
    /// Takes a buffer of this class, the most recently freed first (its pages are the most
    /// likely to be in cache).
    fn take(&mut self, class: usize) -> Option<*mut u8> {
        let i = self.slots[..self.len]
            .iter()
            .rposition(|s| s.class == class)?;
        let slot = self.slots[i];
        self.slots.copy_within(i + 1..self.len, i);
        self.len -= 1;
        self.bytes -= class;
        Some(slot.addr as *mut u8)
    }

    /// Keeps a buffer if there is room; returns whether it was kept.
    fn keep(&mut self, ptr: *mut u8, class: usize) -> bool {
        if self.len == CACHE_SLOTS || self.bytes + class > CACHE_BYTES {
            return false;
        }
        self.slots[self.len] = Slot {
            addr: ptr as usize,
            class,
        };
        self.len += 1;
        self.bytes += class;
        true
    }
}

fn cache() -> std::sync::MutexGuard<'static, Cache> {
    // The critical sections cannot panic; a poisoned lock still holds a consistent cache.
    CACHE.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Fresh memory for a cached class: on Linux mapped with `MAP_POPULATE`, so the kernel sets
/// up and zeroes all its pages in one call instead of one fault per page on first touch (the
/// buffers are written whole right away); elsewhere from `System`. Zeroed either way.
fn fresh(class: Layout) -> *mut u8 {
    #[cfg(target_os = "linux")]
    {
        use std::ffi::{c_int, c_long, c_void};
        const PROT_READ: c_int = 1;
        const PROT_WRITE: c_int = 2;
        const MAP_PRIVATE: c_int = 0x02;
        const MAP_ANONYMOUS: c_int = 0x20;
        const MAP_POPULATE: c_int = 0x8000;
        unsafe extern "C" {
            fn mmap(
                addr: *mut c_void,
                len: usize,
                prot: c_int,
                flags: c_int,
                fd: c_int,
                offset: c_long,
            ) -> *mut c_void;
        }
        // SAFETY: an anonymous private mapping of a non-zero length, owned by the caller.
        let ptr = unsafe {
            mmap(
                std::ptr::null_mut(),
                class.size(),
                PROT_READ | PROT_WRITE,
                MAP_PRIVATE | MAP_ANONYMOUS | MAP_POPULATE,
                -1,
                0,
            )
        };
        // MAP_FAILED is -1.
        if ptr as isize == -1 {
            std::ptr::null_mut()
        } else {
            ptr.cast()
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        // SAFETY: a valid non-zero layout.
        unsafe { System.alloc_zeroed(class) }
    }
}

/// Returns memory from [`fresh`].
///
/// # Safety
/// `ptr` must come from [`fresh`] with this layout and not be used afterwards.
unsafe fn release(ptr: *mut u8, class: Layout) {
    #[cfg(target_os = "linux")]
    {
        use std::ffi::{c_int, c_void};
        unsafe extern "C" {
            fn munmap(addr: *mut c_void, len: usize) -> c_int;
        }
        // SAFETY: the whole mapping made by `fresh`, which nothing uses any more.
        unsafe {
            munmap(ptr.cast(), class.size());
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        // SAFETY: from `System` with this layout (see `fresh`).
        unsafe { System.dealloc(ptr, class) }
    }
}

/// Holds glibc's own mmap threshold at [`LARGE`]; call it once at the start of a process.
///
/// By default glibc raises the threshold above which it maps a request afresh to the size of
/// each mapped block it frees (up to 32 MiB), so that after the first large frees, blocks it
/// used to map come from its heaps instead; there the small allocations that outlive a file
/// (its results) pin the pages around them, and a process that works through many files
/// grows with their number. Measured on the alignment experiment's recipe, 40-min runs on 2
/// threads: 244 MiB peak for 8 files, 509 for 30 and 722 for 60; with the threshold held,
/// 244 and 263 (and 9.2 s instead of 10.0 for 30). Setting it turns the adjustment off. Below
/// [`LARGE`] the heaps serve as before; above it this allocator's cache does.
pub fn hold_mmap_threshold() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::ffi::c_int;
        const M_MMAP_THRESHOLD: c_int = -3;
        unsafe extern "C" {
            fn mallopt(param: c_int, value: c_int) -> c_int;
        }
        let threshold = c_int::try_from(LARGE).expect("1 MiB fits an int");
        // SAFETY: mallopt takes any parameter and value; an unknown one is refused (returns
        // 0), which leaves glibc as it was.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, threshold);
        }
    }
}

/// The system allocator, with large buffers kept for reuse (see the module documentation).
#[derive(Debug, Default, Clone, Copy)]
pub struct ReusingAllocator;

impl ReusingAllocator {
    fn cached(layout: Layout) -> Option<Layout> {
        (layout.size() >= LARGE && layout.align() <= CLASS_ALIGN).then(|| {
            Layout::from_size_align(size_class(layout.size()), CLASS_ALIGN)
                .expect("a class of a valid size is valid")
        })
    }
}

// SAFETY: cached buffers come from `fresh` with their class layout, are handed out only to
// requests of that same class (whose layout they satisfy: size and alignment at least the
// requested), are held by one owner at a time (the cache lock), and go back through `release`
// with their class layout. Everything else is `System`'s.
unsafe impl GlobalAlloc for ReusingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        match Self::cached(layout) {
            Some(class) => cache().take(class.size()).unwrap_or_else(|| fresh(class)),
            // SAFETY: forwarded with the caller's layout.
            None => unsafe { System.alloc(layout) },
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        match Self::cached(layout) {
            Some(class) => {
                let reused = cache().take(class.size());
                match reused {
                    Some(ptr) => {
                        // SAFETY: the buffer has at least `layout.size()` bytes.
                        unsafe { ptr.write_bytes(0, layout.size()) };
                        ptr
                    }
                    None => fresh(class),
                }
            }
            // SAFETY: forwarded with the caller's layout.
            None => unsafe { System.alloc_zeroed(layout) },
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match Self::cached(layout) {
            Some(class) => {
                let kept = cache().keep(ptr, class.size());
                if !kept {
                    // SAFETY: `ptr` came from `fresh` with this class layout.
                    unsafe { release(ptr, class) }
                }
            }
            // SAFETY: `ptr` came from `System` with this layout.
            None => unsafe { System.dealloc(ptr, layout) },
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let new_layout = Layout::from_size_align(new_size, layout.align())
            .expect("the caller guarantees a valid new size");
        match (Self::cached(layout), Self::cached(new_layout)) {
            (None, None) => {
                // SAFETY: forwarded unchanged; `ptr` came from `System` with `layout`.
                unsafe { System.realloc(ptr, layout, new_size) }
            }
            (Some(old), Some(new)) if old.size() == new.size() => ptr,
            _ => {
                // SAFETY: a valid layout; the old block holds `layout.size()` bytes, of which
                // the smaller count is copied, and is then freed with its own layout.
                unsafe {
                    let new = self.alloc(new_layout);
                    if !new.is_null() {
                        std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                        self.dealloc(ptr, layout);
                    }
                    new
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_are_an_eighth_of_a_power_of_two_apart() {
        assert_eq!(size_class(LARGE), LARGE);
        assert_eq!(size_class(LARGE + 1), LARGE + LARGE / 8);
        for size in [17, 100, 4095, 28_800_000, 28_800_001, 1 << 40] {
            let c = size_class(size);
            assert!(c >= size && (c - size) * 8 <= size, "{size} -> {c}");
            assert_eq!(size_class(c), c, "a class is its own class");
        }
        assert_eq!(size_class(28_800_000), size_class(28_800_064));
    }

    #[test]
    fn buffers_are_reused_zeroed_grown_and_freed() {
        let a = ReusingAllocator;
        let size = 3 * LARGE + 12_345;
        let layout = Layout::from_size_align(size, 8).unwrap();
        // SAFETY: non-zero layouts; memory is used within its size and freed with the layout
        // it was allocated (or last reallocated) with.
        unsafe {
            let p = a.alloc(layout);
            assert!(!p.is_null() && (p as usize).is_multiple_of(8));
            p.write_bytes(0xA5, size);
            a.dealloc(p, layout);
            // Another buffer of the same class, asked zeroed: it is zero.
            let q = a.alloc_zeroed(Layout::from_size_align(size + 100, 64).unwrap());
            assert!(
                std::slice::from_raw_parts(q, size + 100)
                    .iter()
                    .all(|&b| b == 0)
            );
            q.write_bytes(7, size + 100);
            // Growing within the class keeps the place; beyond it the contents move.
            let r = a.realloc(
                q,
                Layout::from_size_align(size + 100, 64).unwrap(),
                size + 200,
            );
            assert_eq!(r, q);
            let s = a.realloc(
                r,
                Layout::from_size_align(size + 200, 64).unwrap(),
                4 * size,
            );
            // Only the first size + 100 bytes were ever written.
            assert!(
                std::slice::from_raw_parts(s, size + 100)
                    .iter()
                    .all(|&b| b == 7)
            );
            // Shrinking below the cached sizes hands the bytes to the system allocator.
            let t = a.realloc(s, Layout::from_size_align(4 * size, 64).unwrap(), 100);
            assert!(std::slice::from_raw_parts(t, 100).iter().all(|&b| b == 7));
            a.dealloc(t, Layout::from_size_align(100, 64).unwrap());
            // Small and over-aligned requests are the system's.
            let u = a.alloc(Layout::from_size_align(LARGE, 4096).unwrap());
            assert_eq!(u as usize % 4096, 0);
            a.dealloc(u, Layout::from_size_align(LARGE, 4096).unwrap());
        }
    }

    #[test]
    fn the_cache_is_bounded() {
        let mut c = Cache {
            slots: [Slot { addr: 0, class: 0 }; CACHE_SLOTS],
            len: 0,
            bytes: 0,
        };
        for i in 0..CACHE_SLOTS {
            assert!(c.keep((i + 1) as *mut u8, LARGE));
        }
        assert!(!c.keep(usize::MAX as *mut u8, LARGE), "slots full");
        assert_eq!(
            c.take(LARGE),
            Some(CACHE_SLOTS as *mut u8),
            "most recent first"
        );
        assert!(!c.keep(std::ptr::dangling_mut(), CACHE_BYTES), "bytes full");
        assert_eq!(c.take(2 * LARGE), None);
    }
}
