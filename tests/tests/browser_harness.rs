//! Smoke test of the browser harness itself against the real server: a headless Chromium opens the
//! console, a screenshot is written, and console errors are captured (and only real ones).

use std::time::{Duration, Instant};

use system_tests::Server;
use system_tests::browser::Browser;

#[tokio::test]
async fn the_browser_harness_loads_the_console_and_captures_console_errors() {
    let started = Instant::now();
    let server = Server::start();
    let Some(browser) = Browser::start().await else { return };
    browser.sign_in(&server).await;
    eprintln!("browser ready after {:?}", started.elapsed());

    browser.goto(&server.url("/")).await;
    let title = browser.client().title().await.expect("a title");
    assert!(title.contains("Muscle Lab"), "title: {title:?}");
    let loaded = "document.readyState === 'complete'";
    assert_eq!(browser.wait_until("the page to finish loading", loaded, Duration::from_secs(10)).await, true);
    let shot = browser.screenshot("harness-index").await;
    let png = std::fs::read(&shot).expect("the screenshot was written");
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 1000, "not a PNG: {} bytes", png.len());

    let errors = browser.console_errors().await;
    assert!(errors.is_empty(), "the index page logged errors: {errors:#?}");

    assert_eq!(browser.eval("console.error('deliberate'); return 1").await, 1);
    let errors = browser.console_errors().await;
    assert!(errors.iter().any(|e| e.contains("deliberate")), "console.error was not captured: {errors:#?}");
    assert!(browser.console_errors().await.is_empty(), "errors are reported once");

    browser.close().await;
    eprintln!("smoke test took {:?}", started.elapsed());
}
