// cellalign: the command-line tool.
#include <CLI/CLI.hpp>

int main(int argc, char** argv) {
  CLI::App app{"cellalign: robot-to-workpiece alignment from single-point images"};
  app.require_subcommand(1);
  CLI11_PARSE(app, argc, argv);
  return 0;
}
