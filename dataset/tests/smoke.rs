mod common;
use common::*;
use nf_dataset::Loader;

#[test]
fn loads_a_batch() {
    let dir = tempfile::tempdir().unwrap();
    write_set(dir.path(), 2, 6, 3);
    let mut l = Loader::open(&config(dir.path()), &expect(), 1, 2, 0..2, 2, None).unwrap();
    for _ in 0..5 {
        let b = l.next_batch().unwrap();
        assert_eq!(b.batch.latents.dims(), &[4, C, 8, H, W]);
        println!("{:?} {:?}", b.clip_ids, b.origins);
    }
    println!("{}", serde_json::to_string(&l.cursor()).unwrap());
    println!("{:?}", l.stats());
}
