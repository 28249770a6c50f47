// MathJax configuration for pymdownx.arithmatex (generic mode), as in the Material docs.
// The MathJax bundle itself is local (javascripts/mathjax/tex-svg.js): SVG output needs no
// font files, so formulas render without network access.
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"]],
    displayMath: [["\\[", "\\]"]],
    processEscapes: true,
    processEnvironments: true,
  },
  svg: {
    fontCache: "global",
  },
  options: {
    ignoreHtmlClass: ".*|",
    processHtmlClass: "arithmatex",
  },
};

document$.subscribe(() => {
  MathJax.typesetPromise();
});
