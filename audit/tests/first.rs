//! The audit names the caller of a scope's first allocation.

#[global_allocator]
static ALLOCATOR: tribo_audit::Counting = tribo_audit::Counting;

#[inline(never)]
fn allocates_on_purpose(n: usize) -> usize {
    let v = std::hint::black_box(vec![7u64; n]);
    v.iter().sum::<u64>() as usize + std::hint::black_box(1)
}

#[test]
fn an_injected_allocation_is_named_by_its_caller() {
    let scope = tribo_audit::Scope::begin();
    let sum = allocates_on_purpose(5);
    drop(std::hint::black_box(vec![0u8; 3]));
    let counted = scope.end().expect("the counting allocator is installed");
    assert_eq!(sum, 36);
    assert_eq!(counted.tribo, 2);
    let first = counted.first.expect("the first allocation is caught");
    assert_eq!(first.size, 40, "five u64s");
    let caller = first.caller().expect("a caller is named");
    assert!(
        caller.contains("allocates_on_purpose"),
        "caller {caller}; frames {:#?}",
        first.frames()
    );
    assert!(first.to_string().starts_with("40 bytes, by "), "{first}");
}

#[test]
fn a_scope_without_allocations_catches_none() {
    let scope = tribo_audit::Scope::begin();
    let x = std::hint::black_box(3u64) * 2;
    let counted = scope.end().unwrap();
    assert_eq!(x, 6);
    assert_eq!((counted.tribo, counted.first), (0, None));
}

#[test]
fn an_iceoryx_style_call_is_counted_apart_and_not_caught() {
    let scope = tribo_audit::Scope::begin();
    tribo_audit::in_ipc(|| drop(std::hint::black_box(vec![1u8; 8])));
    let counted = scope.end().unwrap();
    assert_eq!((counted.tribo, counted.ipc, counted.first), (0, 1, None));
}
