// `specstream render IN OUT.png`: a picture of a point cloud (software splats, z-buffer,
// Lambert shading), coloured by normal, colour, patch, displacement or sampling density.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/progress.hpp"
#include "specstream/layout/layout.hpp"
#include "specstream/render/render.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

struct RenderOptions {
  std::string input, output, reference, compare, view = "auto", color = "grey";
  std::string normals = "estimated";
  int width = 800, height = 600, supersample = 2;
  bool perspective = false, strict = false;
  double splat_size = 1.5;
  uint32_t max_patch_points = 4000;
  double max_aperture_deg = 90;
};

struct Panel {
  std::string name;
  LoadedCloud cloud;
  std::vector<float> spacing;
  std::vector<std::array<float, 3>> fitted;  // plane-fit normals for shading
  std::vector<float> values;  // displacement or log10 density
  std::vector<render::Rgb> colors;
};

std::string base_name(const std::string& path) {
  return std::filesystem::path(path).filename().string();
}

void require(bool ok, const std::string& what) {
  if (!ok) throw Error(what);
}

void run_render(const RenderOptions& o) {
  ThreadLimit threads;
  set_progress_quiet(global_options().quiet);
  const auto t_start = std::chrono::steady_clock::now();
  const std::string mode = o.color;
  const bool diverging = mode == "displacement";
  const bool legend = mode == "displacement" || mode == "density";
  if (mode == "displacement" && o.reference.empty())
    throw UsageError("--color displacement needs --reference (the cloud to measure from)");

  std::vector<Panel> panels(o.compare.empty() ? 1 : 2);
  panels[0].name = o.input;
  if (!o.compare.empty()) panels[1].name = o.compare;
  using Clock = std::chrono::steady_clock;
  auto seconds_since = [](Clock::time_point t) {
    return std::chrono::duration<double>(Clock::now() - t).count();
  };
  auto t0 = Clock::now();
  for (Panel& p : panels) {
    p.cloud = load_points(p.name, o.strict);
    require(!p.cloud.points.empty(), p.name + ": no valid points to render");
  }
  LoadedCloud ref;
  if (!o.reference.empty()) {
    ref = load_points(o.reference, o.strict);
    for (const Panel& p : panels)
      if (ref.points.size() != p.cloud.points.size())
        throw Error(p.name + " has " + std::to_string(p.cloud.points.size()) + " points but " +
                    o.reference + " has " + std::to_string(ref.points.size()) +
                    "; --reference needs the same points in the same order");
  }

  const double t_load = seconds_since(t0);
  t0 = Clock::now();
  const bool fit_normals = o.normals == "estimated";
  double lo = 0, hi = 0;
  for (Panel& p : panels) {
    const auto& pts = p.cloud.points;
    if (!fit_normals && !(p.cloud.attributes & kAttrNormal))
      note("warning: " + p.name + " has no normals; drawn unshaded (use --normals estimated)");
    render::LocalGeometry geometry = render::local_geometry(pts, 8, fit_normals);
    p.spacing = std::move(geometry.spacing);
    p.fitted = std::move(geometry.normals);
    if (mode == "grey") {
    } else if (mode == "normal") {
      require(p.cloud.attributes & kAttrNormal, p.name + ": --color normal needs normals");
      p.colors = render::colors_by_normal(pts);
    } else if (mode == "rgb") {
      require(p.cloud.attributes & kAttrColor, p.name + ": --color rgb needs per-point colours");
      p.colors = render::colors_by_rgb(pts);
    } else if (mode == "patch") {
      require(p.cloud.attributes & kAttrNormal,
              p.name + ": --color patch needs normals (the patch layout is built from them)");
      layout::LayoutParams lp;
      lp.max_patch_points = o.max_patch_points;
      lp.max_aperture = o.max_aperture_deg * M_PI / 180;
      const layout::PatchLayout layout = layout::build_layout(pts, lp);
      p.colors = render::colors_by_id(layout.home_patch);
      char line[160];
      std::snprintf(line, sizeof line, "%s: %zu patches (%.0f points/patch)", p.name.c_str(),
                    layout.patches.size(), double(pts.size()) / layout.patches.size());
      note(line);
    } else if (mode == "displacement") {
      const bool ref_normals = ref.attributes & kAttrNormal;
      require(ref_normals || (p.cloud.attributes & kAttrNormal),
              "--color displacement needs normals on " + o.reference + " or " + p.name);
      p.values.resize(pts.size());
      for (size_t i = 0; i < pts.size(); ++i) {
        const float* n = ref_normals ? ref.points[i].n : pts[i].n;
        double d = 0;
        for (int k = 0; k < 3; ++k) d += (pts[i].p[k] - ref.points[i].p[k]) * n[k];
        p.values[i] = float(d);
      }
      std::vector<float> mag(p.values.size());
      for (size_t i = 0; i < mag.size(); ++i) mag[i] = std::abs(p.values[i]);
      hi = std::max(hi, render::quantile(mag, 0.99));
    } else if (mode == "density") {
      // Points per unit area from the distance to the 24th neighbour (k = 8, used for the
      // splats, fluctuates by ~35% point to point on random samples; 24 by ~20%), log10 for
      // the colour map.
      const std::vector<float> s24 = render::local_spacing(pts, 24);
      p.values.resize(pts.size());
      for (size_t i = 0; i < pts.size(); ++i)
        p.values[i] = float(-2 * std::log10(std::max(double(s24[i]), 1e-300)));
      // Range: 1st..99th percentile, but at least a factor 2 either side of the median, so a
      // uniformly sampled surface shows as one colour instead of stretched noise.
      const double med = render::quantile(p.values, 0.5);
      const double q0 = std::min(render::quantile(p.values, 0.01), med - std::log10(2.0));
      const double q1 = std::max(render::quantile(p.values, 0.99), med + std::log10(2.0));
      lo = &p == &panels[0] ? q0 : std::min(lo, q0);
      hi = &p == &panels[0] ? q1 : std::max(hi, q1);
    } else {
      throw UsageError("--color: unknown mode '" + mode + "'");
    }
  }
  if (mode == "displacement") {
    if (!(hi > 0)) hi = 1e-12;
    lo = -hi;
  }
  if (mode == "density" && !(hi > lo)) hi = lo + 1;
  if (legend)
    for (Panel& p : panels) p.colors = render::colors_by_value(p.values, lo, hi, diverging);
  // Colours are final (patch layout and normal colours used the file's normals); shade with
  // the fitted ones from here on.
  for (Panel& p : panels)
    if (fit_normals)
      for (size_t i = 0; i < p.cloud.points.size(); ++i)
        for (int k = 0; k < 3; ++k) p.cloud.points[i].n[k] = p.fitted[i][k];
  const double t_prepare = seconds_since(t0);

  // Layout: panels side by side, a legend strip below when the colours encode a value.
  const int legend_h = legend ? 44 : 0;
  const int panel_w = o.width / int(panels.size());
  const int panel_h = o.height - legend_h;
  if (panel_w < 16 || panel_h < 16) throw UsageError("image too small for this layout");
  const int ss = o.supersample;
  std::vector<std::span<const Point>> clouds;
  for (const Panel& p : panels) clouds.emplace_back(p.cloud.points);
  const render::Camera camera = render::fit_camera(
      clouds, render::parse_view(o.view, o.perspective), panel_w * ss, panel_h * ss);
  render::RenderParams rp;
  rp.splat_scale = o.splat_size;
  rp.min_radius_px *= ss;
  rp.max_radius_px *= ss;
  rp.shade = mode != "normal";

  uint64_t total = 0;
  for (const Panel& p : panels) total += p.cloud.points.size();
  render::Image out(o.width, o.height, render::kBackground);
  t0 = Clock::now();
  {
    Progress progress("render", total);
    for (size_t k = 0; k < panels.size(); ++k) {
      render::Image big(panel_w * ss, panel_h * ss, render::kBackground);
      render::render_points(panels[k].cloud.points, panels[k].colors, panels[k].spacing, camera,
                            rp, big, &progress);
      out.paste(render::downsample(big, ss), int(k) * panel_w, 0);
    }
    progress.finish();
  }
  const double t_render = seconds_since(t0);
  const render::Rgb ink{40, 40, 40};
  if (panels.size() > 1)
    for (size_t k = 0; k < panels.size(); ++k)
      render::draw_text(out, int(k) * panel_w + 8, 8, base_name(panels[k].name), ink, 2);
  std::string range_text;
  if (legend) {
    const int bar_w = std::min(o.width - 40, 420);
    const int bx = (o.width - bar_w) / 2, by = o.height - legend_h + 6;
    std::string left, middle, right;
    if (diverging) {
      left = "-" + render::format_value(hi);
      middle = "0 DISPLACEMENT";
      right = "+" + render::format_value(hi);
      range_text = "displacement along the normal: colour range -" + render::format_value(hi) +
                   " .. +" + render::format_value(hi) + " (99th percentile of |d|)";
    } else {
      left = render::format_value(std::pow(10.0, lo));
      middle = "POINTS PER UNIT AREA (LOG)";
      right = render::format_value(std::pow(10.0, hi));
      range_text = "density: colour range " + left + " .. " + right +
                   " points per unit area (1st..99th percentile, log scale)";
    }
    render::draw_colorbar(out, bx, by, bar_w, 14, diverging, left, middle, right);
  }
  t0 = Clock::now();
  render::write_png(o.output, out);
  const double t_write = seconds_since(t0);
  char line[384];
  std::snprintf(line, sizeof line,
                "render: wrote %s (%dx%d, %llu points, colour %s) in %.2f s (read %.2f s, "
                "spacing/normals/colours %.2f s, splats %.2f s, png %.2f s)",
                o.output.c_str(), o.width, o.height, static_cast<unsigned long long>(total),
                mode.c_str(), seconds_since(t_start), t_load, t_prepare, t_render, t_write);
  if (!range_text.empty()) note(range_text);
  note(line);
}

CommandRegistration reg("render", 120, [](CLI::App& app) {
  auto o = std::make_shared<RenderOptions>();
  auto* sub = app.add_subcommand("render", "Render a point cloud to a PNG picture");
  sub->add_option("input", o->input, "Point file (.ply .xyz .pts .off) or store")->required();
  sub->add_option("output", o->output, "Output picture (.png)")->required();
  sub->add_option("--width", o->width, "Image width in pixels (both panels with --compare)")
      ->capture_default_str()
      ->check(CLI::Range(32, 8192));
  sub->add_option("--height", o->height, "Image height in pixels")
      ->capture_default_str()
      ->check(CLI::Range(32, 8192));
  sub->add_option("--view", o->view,
                  "auto (three-quarter view over the principal axes), front (along -z), top "
                  "(along -y), side (along -x), or a viewing direction x,y,z")
      ->capture_default_str();
  sub->add_flag("--perspective", o->perspective, "Perspective instead of orthographic projection");
  sub->add_option("--color", o->color,
                  "grey (shaded), normal (normal as RGB), rgb (the points' colours), patch "
                  "(patch layout), displacement (from --reference, along the normal), density "
                  "(points per unit area, log scale)")
      ->capture_default_str()
      ->check(CLI::IsMember({"grey", "normal", "rgb", "patch", "displacement", "density"}));
  sub->add_option("--reference", o->reference,
                  "Cloud with the same points in the same order, for --color displacement");
  sub->add_option("--compare", o->compare,
                  "Second cloud rendered beside the first with the same camera (before/after)");
  sub->add_option("--splat-size", o->splat_size, "Splat radius in local point spacings")
      ->capture_default_str()
      ->check(CLI::Range(0.1, 10.0));
  sub->add_option("--supersample", o->supersample, "Antialiasing factor (1 = off)")
      ->capture_default_str()
      ->check(CLI::Range(1, 4));
  sub->add_option("--max-patch-points", o->max_patch_points,
                  "--color patch: maximum points per patch")
      ->capture_default_str();
  sub->add_option("--max-aperture", o->max_aperture_deg,
                  "--color patch: normal cone aperture bound, degrees")
      ->capture_default_str()
      ->check(CLI::Range(1.0, 179.0));
  sub->add_option("--normals", o->normals,
                  "Normals for shading: estimated (plane fit to 8 neighbours: shows the geometry "
                  "as it is, noise included) or stored (the file's)")
      ->capture_default_str()
      ->check(CLI::IsMember({"estimated", "stored"}));
  sub->add_flag("--strict", o->strict, "Reject points with invalid coordinates or normals");
  sub->footer(
      "Examples:\n"
      "  specstream render scan.ply scan.png\n"
      "  specstream render noisy.ply pair.png --compare smooth.ply --width 1200 --height 500\n"
      "  specstream render smooth.ply disp.png --color displacement --reference noisy.ply\n"
      "  specstream render scan.ply patches.png --color patch --view 0,-1,-1 --perspective");
  sub->callback([o] { run_render(*o); });
});

}  // namespace
}  // namespace specstream::cli
