//! [`RtService`]: iceoryx2's `ipc::Service` with a process-local reference count that does not
//! touch the heap once warm, so a control loop can loan and send samples without allocating.
//!
//! # What allocates in iceoryx2 0.10.0, and why
//!
//! Every `Publisher::loan_uninit()` (and `loan`, `loan_slice_uninit`, `loan_flatbuffer`,
//! `send_copy`, which all go through it) takes a chunk from the shared-memory pool — no heap —
//! and then wraps it in a `SampleMutUninit`, whose constructor `SampleMutUninit::new` calls
//! `ChunkMutSharedState::new` (iceoryx2's `port::details::chunk_mut_shared_state`). That calls
//! `Service::ArcThreadSafetyPolicy::new(ChunkMutInnerSharedState { .. })`, and for
//! `ipc::Service` the policy is `SingleThreaded` (the `ArcThreadSafetyPolicy` associated type
//! of `impl Service for ipc::Service`), whose `new` is `Rc::new(value)` (iceoryx2-cal
//! `arc_sync_policy::single_threaded::SingleThreaded::new`): one heap allocation per loan.
//! `SampleMut::send(self)` consumes the sample, so the `Rc` is dropped after each send: one
//! free per send. iceoryx2 has no hook to reuse that `Rc` (no allocator option on the publisher
//! builder, no send that keeps the sample), so pre-loaning a pool of samples does not help
//! either: sending frees each sample's `Rc`, and refilling the pool allocates again.
//! `ipc_threadsafe::Service` has the same problem with an `Arc`. Receiving, `notify`,
//! `try_wait` and `timed_wait` do not allocate.
//!
//! # The fix
//!
//! `Service` is a trait whose associated types pick every building block. [`RtService`] takes
//! all of them from `ipc::Service` (by projection, so they stay identical even across an
//! iceoryx2 update) except `ArcThreadSafetyPolicy`, the process-local shared handle, which is
//! [`LocalArc`]: an `Rc` whose memory comes from a per-thread free list of fixed-size blocks.
//! A freed handle's block goes back on the list and the next loan takes it, so after the first
//! few ticks a loan/send costs no allocation and no free. Shared memory, names, attributes and
//! connections are exactly those of `ipc::Service`: a peer that uses plain `ipc::Service`
//! (another process, another language binding) sees no difference.
//!
//! The price: implementing `Service` outside iceoryx2 needs its `#[doc(hidden)]`
//! `service::internal::ServiceInternal` trait (all default methods); an iceoryx2 upgrade may
//! change that and has to be checked (the tests `no_alloc` and `interop` do).

use core::alloc::Layout;
use core::cell::Cell;
use core::fmt;
use core::marker::PhantomData;
use core::ops::Deref;
use core::ptr::NonNull;

use iceoryx2::prelude::ipc;
use iceoryx2::service::Service;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_cal::arc_sync_policy::{ArcSyncPolicy, ArcSyncPolicyCreationError, LockGuard};

/// `ipc::Service` with [`LocalArc`] as its process-local handle: see the module docs.
#[derive(Debug, Clone)]
pub struct RtService {}

type Ipc = ipc::Service;

impl Service for RtService {
    type ServiceNameHasher = <Ipc as Service>::ServiceNameHasher;
    type StaticStorage = <Ipc as Service>::StaticStorage;
    type ConfigSerializer = <Ipc as Service>::ConfigSerializer;
    type PersistentDynamicStorage<T: fmt::Debug + Send + Sync + ZeroCopySend + 'static> =
        <Ipc as Service>::PersistentDynamicStorage<T>;
    type Bag = <Ipc as Service>::Bag;
    type DynamicStorage<T: fmt::Debug + Send + Sync + ZeroCopySend + 'static> =
        <Ipc as Service>::DynamicStorage<T>;
    type SharedMemory = <Ipc as Service>::SharedMemory;
    type ResizableSharedMemory = <Ipc as Service>::ResizableSharedMemory;
    type Connection = <Ipc as Service>::Connection;
    type Event = <Ipc as Service>::Event;
    type Monitoring = <Ipc as Service>::Monitoring;
    type Reactor = <Ipc as Service>::Reactor;
    type ArcThreadSafetyPolicy<T: Send + fmt::Debug + Abandonable> = LocalArc<T>;
    type BlackboardMgmt<K: Send + Sync + fmt::Debug + ZeroCopySend + 'static> =
        <Ipc as Service>::BlackboardMgmt<K>;
    type BlackboardPayload = <Ipc as Service>::BlackboardPayload;
    type UniqueId = <Ipc as Service>::UniqueId;
}

impl iceoryx2::service::internal::ServiceInternal<RtService> for RtService {}

struct Inner<T> {
    strong: Cell<usize>,
    value: T,
}

/// A single-threaded reference-counted handle like `Rc<T>` (neither `Send` nor `Sync`), whose
/// memory is recycled through a per-thread free list instead of going back to the allocator.
pub struct LocalArc<T: Send + fmt::Debug + Abandonable> {
    ptr: NonNull<Inner<T>>,
    _owns: PhantomData<Inner<T>>,
    _not_send: PhantomData<*const ()>,
}

impl<T: Send + fmt::Debug + Abandonable> LocalArc<T> {
    fn inner(&self) -> &Inner<T> {
        // SAFETY: `ptr` was initialised by `new` and its block is freed only by the last
        // handle (in `drop` or `abandon_in_place`); `self` is a live handle, so the `Inner` is
        // alive for `&self`'s lifetime. Only shared references to it exist while more than one
        // handle does (the count is a `Cell`).
        unsafe { self.ptr.as_ref() }
    }
}

impl<T: Send + fmt::Debug + Abandonable> Clone for LocalArc<T> {
    fn clone(&self) -> Self {
        let strong = &self.inner().strong;
        // Like `Rc`: overflowing the count would be a use-after-free later.
        let n = strong
            .get()
            .checked_add(1)
            .unwrap_or_else(|| std::process::abort());
        strong.set(n);
        Self {
            ptr: self.ptr,
            _owns: PhantomData,
            _not_send: PhantomData,
        }
    }
}

impl<T: Send + fmt::Debug + Abandonable> Drop for LocalArc<T> {
    fn drop(&mut self) {
        let n = {
            let strong = &self.inner().strong;
            strong.set(strong.get() - 1);
            strong.get()
        };
        if n == 0 {
            // SAFETY: the count just reached 0, so this was the last handle and nothing else
            // can reach the value or the block. The value was initialised by `new` and is
            // dropped exactly once, here; the block came from `pool::alloc` with this very
            // layout and is not touched again.
            unsafe {
                core::ptr::drop_in_place(&mut (*self.ptr.as_ptr()).value);
                pool::free(self.ptr.as_ptr().cast(), Layout::new::<Inner<T>>());
            }
        }
    }
}

impl<T: Send + fmt::Debug + Abandonable> fmt::Debug for LocalArc<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LocalArc")
            .field("data", &self.inner().value)
            .finish()
    }
}

impl<T: Send + fmt::Debug + Abandonable> Abandonable for LocalArc<T> {
    /// As iceoryx2's `SingleThreaded`: the last handle abandons the value, others just let go.
    unsafe fn abandon_in_place(mut this: NonNull<Self>) {
        // SAFETY: `abandon_in_place`'s contract: `this` points to a valid handle that the
        // caller does not use (or drop) afterwards, and no other reference to it exists.
        let this = unsafe { this.as_mut() };
        if this.inner().strong.get() == 1 {
            // SAFETY: the count is 1, so this is the only handle: the value (initialised by
            // `new`) is abandoned once and never used again, as `T::abandon_in_place` requires,
            // and the block, from `pool::alloc` with this layout, is returned exactly once.
            unsafe {
                T::abandon_in_place(NonNull::from_mut(&mut (*this.ptr.as_ptr()).value));
                pool::free(this.ptr.as_ptr().cast(), Layout::new::<Inner<T>>());
            }
        } else {
            // SAFETY: other handles exist, so dropping this one only decrements the count (the
            // value and block stay); `this` is valid and the caller forgets it afterwards, so
            // it is dropped exactly once.
            unsafe { core::ptr::drop_in_place(this) };
        }
    }
}

/// Access to the value; there is nothing to lock in a single-threaded handle.
pub struct Guard<'parent, T> {
    value: &'parent T,
}

impl<T> Deref for Guard<'_, T> {
    type Target = T;

    fn deref(&self) -> &T {
        self.value
    }
}

impl<'parent, T: Send + fmt::Debug + Abandonable> LockGuard<'parent, T> for Guard<'parent, T> {}

impl<T: Send + fmt::Debug + Abandonable> ArcSyncPolicy<T> for LocalArc<T> {
    type LockGuard<'parent>
        = Guard<'parent, T>
    where
        Self: 'parent,
        T: 'parent;

    fn new(value: T) -> Result<Self, ArcSyncPolicyCreationError> {
        let Some(block) = NonNull::new(pool::alloc(Layout::new::<Inner<T>>())) else {
            return Err(ArcSyncPolicyCreationError::InsufficientResources);
        };
        let ptr = block.cast::<Inner<T>>();
        // SAFETY: `pool::alloc` returned a non-null block that no one else holds, of at least
        // `size_of::<Inner<T>>()` bytes and aligned to at least `align_of::<Inner<T>>()` (a
        // size class's block is a power of two ≥ the size, 64-aligned; any other layout comes
        // from the allocator as asked); `write` initialises it without reading it.
        unsafe {
            ptr.as_ptr().write(Inner {
                strong: Cell::new(1),
                value,
            })
        };
        Ok(Self {
            ptr,
            _owns: PhantomData,
            _not_send: PhantomData,
        })
    }

    fn lock(&self) -> Self::LockGuard<'_> {
        Guard {
            value: &self.inner().value,
        }
    }
}

/// Per-thread free lists of fixed-size blocks, one per power-of-two size from 32 B to 64 KiB,
/// all aligned to 64 B. A block is taken from the global allocator the first time its size is
/// needed and kept for reuse when freed, so the lists never hold more blocks than were live at
/// once. Larger or more aligned layouts go straight to the allocator (none are on a hot path).
mod pool {
    use std::alloc::{self as heap, Layout};
    use std::cell::Cell;
    use std::ptr;

    const MIN_SHIFT: u32 = 5;
    const CLASSES: usize = 12;
    const BLOCK_ALIGN: usize = 64;

    /// A free block's first word: the next free block of its class.
    struct Free {
        next: *mut Free,
    }

    struct Lists {
        heads: [Cell<*mut Free>; CLASSES],
    }

    impl Drop for Lists {
        fn drop(&mut self) {
            for (class, head) in self.heads.iter().enumerate() {
                let mut p = head.replace(ptr::null_mut());
                while !p.is_null() {
                    // SAFETY: every listed block is unused, starts with the `Free` that `free`
                    // wrote, and was allocated with `block_layout(class)` (blocks of a class
                    // come only from `alloc`'s `heap::alloc(block_layout(class))`); each is
                    // unlinked before it is given back, so none is freed twice.
                    unsafe {
                        let next = (*p).next;
                        heap::dealloc(p.cast(), block_layout(class));
                        p = next;
                    }
                }
            }
        }
    }

    thread_local! {
        static LISTS: Lists = const {
            Lists {
                heads: [const { Cell::new(ptr::null_mut()) }; CLASSES],
            }
        };
    }

    fn class_of(layout: Layout) -> Option<usize> {
        if layout.align() > BLOCK_ALIGN {
            return None;
        }
        let size = layout.size().max(1 << MIN_SHIFT).next_power_of_two();
        let class = (size.trailing_zeros() - MIN_SHIFT) as usize;
        (class < CLASSES).then_some(class)
    }

    fn block_layout(class: usize) -> Layout {
        // Power-of-two sizes up to 64 KiB with a 64 B alignment are always valid layouts.
        Layout::from_size_align(1 << (MIN_SHIFT as usize + class), BLOCK_ALIGN).unwrap()
    }

    /// A block for `layout` (non-zero size), or null when the allocator fails.
    pub(super) fn alloc(layout: Layout) -> *mut u8 {
        let Some(class) = class_of(layout) else {
            // SAFETY: callers pass a non-zero size (see the doc; the one caller asks for an
            // `Inner<T>`, which holds a counter), as `heap::alloc` requires.
            return unsafe { heap::alloc(layout) };
        };
        let reused = LISTS
            .try_with(|l| {
                let head = l.heads[class].get();
                if !head.is_null() {
                    // SAFETY: a listed block is unused, aligned for a `Free` and starts with
                    // the `Free` that `free` wrote; it is unlinked here, so only we hold it.
                    l.heads[class].set(unsafe { (*head).next });
                }
                head
            })
            .unwrap_or(ptr::null_mut());
        if reused.is_null() {
            // SAFETY: a class's block layout has a non-zero size (at least 32 B).
            unsafe { heap::alloc(block_layout(class)) }
        } else {
            reused.cast()
        }
    }

    /// Returns a block from [`alloc`] with the same `layout`.
    ///
    /// # Safety
    ///
    /// `p` came from `alloc(layout)` and is not used afterwards.
    pub(super) unsafe fn free(p: *mut u8, layout: Layout) {
        let Some(class) = class_of(layout) else {
            // SAFETY: by the contract `p` came from `alloc(layout)`, which for a layout without
            // a size class is `heap::alloc(layout)`: it goes back with the same layout, once.
            unsafe { heap::dealloc(p, layout) };
            return;
        };
        let kept = LISTS.try_with(|l| {
            let block = p.cast::<Free>();
            // SAFETY: the caller gave the block up (not used afterwards), and a class's block
            // is at least 32 B and 64-aligned, enough for a `Free`; writing does not read it.
            unsafe {
                block.write(Free {
                    next: l.heads[class].get(),
                })
            };
            l.heads[class].set(block);
        });
        // During thread exit the lists may be gone: give the block back instead.
        if kept.is_err() {
            // SAFETY: `p` is a block of `class` (from `alloc(layout)`), and every block of a
            // class was allocated with `block_layout(class)`; it was not listed, so this is
            // its only release.
            unsafe { heap::dealloc(p, block_layout(class)) };
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn freed_blocks_are_reused_per_size_class() {
            let small = Layout::from_size_align(40, 8).unwrap();
            let a = alloc(small);
            // SAFETY (here and below): each block goes back with the layout it was allocated
            // with and is not used afterwards (only its address is compared).
            unsafe { free(a, small) };
            // Same class (33..=64 B): the same block comes back.
            let b = alloc(Layout::from_size_align(64, 16).unwrap());
            assert_eq!(a, b);
            unsafe { free(b, Layout::from_size_align(64, 16).unwrap()) };
            // Another class does not take it.
            let c = alloc(Layout::from_size_align(100, 8).unwrap());
            assert_ne!(a, c);
            assert_eq!(c as usize % BLOCK_ALIGN, 0);
            unsafe { free(c, Layout::from_size_align(100, 8).unwrap()) };
            // Too large or too aligned: plain allocator.
            assert_eq!(class_of(Layout::from_size_align(1 << 17, 8).unwrap()), None);
            assert_eq!(class_of(Layout::from_size_align(64, 128).unwrap()), None);
            assert_eq!(class_of(Layout::from_size_align(1, 1).unwrap()), Some(0));
            assert_eq!(
                class_of(Layout::from_size_align(1 << 16, 8).unwrap()),
                Some(CLASSES - 1)
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::rc::Rc;

    #[derive(Debug)]
    struct Probe(Rc<Cell<u32>>);

    // SAFETY: `Probe` holds an `Rc`, which is not `Send`; `LocalArc` asks `T: Send` only as
    // iceoryx2's policy trait does. These tests create, clone and drop every probe, its
    // handles and its `Rc` on the test's own thread, so the `Rc` count is never touched from
    // two threads.
    unsafe impl Send for Probe {}

    impl Drop for Probe {
        fn drop(&mut self) {
            self.0.set(self.0.get() + 1);
        }
    }

    impl Abandonable for Probe {
        unsafe fn abandon_in_place(_this: NonNull<Self>) {}
    }

    #[test]
    fn the_value_drops_with_the_last_handle() {
        let drops = Rc::new(Cell::new(0));
        let a = LocalArc::new(Probe(drops.clone())).unwrap();
        let b = a.clone();
        assert!(core::ptr::eq(&*a.lock(), &*b.lock()));
        drop(a);
        assert_eq!(drops.get(), 0);
        drop(b);
        assert_eq!(drops.get(), 1);
    }

    #[test]
    fn abandoning_the_last_handle_skips_the_destructor() {
        let drops = Rc::new(Cell::new(0));
        let a = LocalArc::new(Probe(drops.clone())).unwrap();
        let b = a.clone();
        b.abandon();
        assert_eq!(drops.get(), 0, "a shared handle only lets go");
        a.abandon();
        assert_eq!(drops.get(), 0, "the last one abandons the value");
    }
}
