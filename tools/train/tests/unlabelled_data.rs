//! Clone-driven data without the expert's labels loads as unlabelled and never reaches the
//! policy: a policy fit on a corpus that holds such episodes trains on the labelled ones only.

use gaitd_train::dagger::collect_clone;
use gaitd_train::mlp::FitOptions;
use gaitd_train::roles::{train_policy, Corpus, PolicyNet};

#[test]
fn unlabelled_episodes_load_as_such_and_the_policy_skips_them() {
    let dir = std::env::temp_dir().join(format!("gaitd-train-unlabelled-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let dreamer = gaitd_weights::random(1, &[16]).unwrap();
    collect_clone(&dir.join("labelled"), &dreamer, 2, 0.2, 3, true).unwrap();
    collect_clone(&dir.join("unlabelled"), &dreamer, 2, 0.2, 3, false).unwrap();
    let labelled = gaitd_train::dataset::load(&dir.join("labelled"), 0).unwrap();
    let unlabelled = gaitd_train::dataset::load(&dir.join("unlabelled"), 1).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(labelled.iter().all(|e| !e.unlabelled && e.label.len() == e.len()));
    assert!(unlabelled
        .iter()
        .all(|e| e.unlabelled && e.label.is_empty() && !e.is_empty()));
    // The same episodes: the clone never read the labels.
    assert_eq!(labelled[0].frames, unlabelled[0].frames);

    let n = labelled.len();
    let mut eps = labelled;
    eps.extend(unlabelled);
    let all: Vec<usize> = (0..eps.len()).collect();
    let corpus = Corpus::new(eps, all.clone(), all);
    let net = PolicyNet::new(&[16]).unwrap();
    let mut opts = FitOptions::fresh(1, 1);
    opts.samples_per_epoch = 256;
    opts.batch = 64;
    let (_, m) = train_policy(&corpus, &net, &opts, 0.0, None).unwrap();
    let labelled_ticks: usize = corpus.episodes[..n].iter().map(|e| e.len()).sum();
    assert!(
        m.curve.val_samples > 0 && m.curve.val_samples <= labelled_ticks,
        "{m:?}"
    );
    assert!(m.relative_action_error.is_finite(), "{m:?}");
}
