// The register map header against the integrator's document (docs/plc-interface.md): the same
// addresses, names, types and extension marks in the command and state blocks, the same
// commands, state values, verdicts and result codes. Either one changed alone fails here.
#include <gtest/gtest.h>

#include <fstream>
#include <map>
#include <regex>
#include <sstream>
#include <string>
#include <vector>

#include "cellalign/ports/plc_register_map.hpp"

namespace cellalign {
namespace {

using Row = std::vector<std::string>;

std::string trim(const std::string& s) {
  const auto b = s.find_first_not_of(" \t");
  if (b == std::string::npos) return "";
  const auto e = s.find_last_not_of(" \t");
  return s.substr(b, e - b + 1);
}

std::vector<std::string> read_lines(const std::string& path) {
  std::ifstream in(path);
  std::vector<std::string> lines;
  for (std::string line; std::getline(in, line);) lines.push_back(line);
  return lines;
}

// The table rows (cells trimmed, header and rule rows dropped) between the heading that starts
// with `heading` and the next heading.
std::vector<Row> table_under(const std::vector<std::string>& lines, const std::string& heading) {
  std::vector<Row> rows;
  bool inside = false;
  for (const std::string& line : lines) {
    if (line.rfind('#', 0) == 0) {
      if (inside) break;
      inside = line.rfind(heading, 0) == 0;
      continue;
    }
    if (!inside || line.rfind('|', 0) != 0) continue;
    Row row;
    std::stringstream cells(line.substr(1));
    for (std::string cell; std::getline(cells, cell, '|');) row.push_back(trim(cell));
    if (row.empty() || row[0].find("---") != std::string::npos) continue;
    rows.push_back(row);
  }
  if (!rows.empty()) rows.erase(rows.begin());  // the header row
  return rows;
}

bool is_number(const std::string& s) { return !s.empty() && s.find_first_not_of("0123456789") == std::string::npos; }

// "0 none, 1 NEW_JOB, 2 CAPTURE" -> {0: none, 1: NEW_JOB, 2: CAPTURE}
std::map<int, std::string> codes_in(const std::string& text) {
  std::map<int, std::string> out;
  const std::regex pair(R"((\d+) ([A-Za-z_]+))");
  for (auto it = std::sregex_iterator(text.begin(), text.end(), pair); it != std::sregex_iterator(); ++it) {
    out.emplace(std::stoi((*it)[1].str()), (*it)[2].str());
  }
  return out;
}

struct DocField {
  std::string name;
  std::string type;
  bool extension = false;
  std::string meaning;
};

std::map<std::size_t, DocField> fields_of(const std::vector<Row>& rows) {
  std::map<std::size_t, DocField> out;
  for (const Row& row : rows) {
    if (row.size() < 4 || !is_number(row[0])) continue;  // "16..19 | — |": reserved
    out[std::stoul(row[0])] = {row[1], row[2], row[3].find("our extension") != std::string::npos, row[3]};
  }
  return out;
}

const char* type_name(plc::RegisterType t) { return t == plc::RegisterType::f32 ? "f32" : "u16"; }

class PlcRegisterMapDoc : public ::testing::Test {
 protected:
  void SetUp() override {
    lines_ = read_lines(std::string(CELLALIGN_TEST_DATA) + "/../../docs/plc-interface.md");
    ASSERT_GT(lines_.size(), 100u) << "docs/plc-interface.md not found or empty";
  }
  std::vector<std::string> lines_;
};

template <std::size_t N>
void expect_block_matches(const std::array<plc::RegisterField, N>& block, const std::map<std::size_t, DocField>& doc) {
  EXPECT_EQ(doc.size(), block.size());
  for (const plc::RegisterField& f : block) {
    const auto it = doc.find(f.address);
    ASSERT_NE(it, doc.end()) << "register " << f.address << " (" << f.name << ") is not in the document";
    EXPECT_EQ(it->second.name, f.name) << "register " << f.address;
    EXPECT_EQ(it->second.type, type_name(f.type)) << "register " << f.address;
    EXPECT_EQ(it->second.extension, f.extension) << "register " << f.address;
  }
}

TEST_F(PlcRegisterMapDoc, CommandBlockMatches) {
  const auto doc = fields_of(table_under(lines_, "## 4."));
  expect_block_matches(plc::kCommandBlock, doc);
  ASSERT_TRUE(doc.contains(plc::command_reg::kCommand));
  const auto codes = codes_in(doc.at(plc::command_reg::kCommand).meaning);
  EXPECT_EQ(codes.size(), plc::kCommandCodes.size());
  for (const auto& c : plc::kCommandCodes) {
    ASSERT_TRUE(codes.contains(static_cast<int>(c.value))) << c.name;
    EXPECT_EQ(codes.at(static_cast<int>(c.value)), c.name);
  }
}

TEST_F(PlcRegisterMapDoc, StateBlockMatches) {
  const auto doc = fields_of(table_under(lines_, "## 5."));
  expect_block_matches(plc::kStateBlock, doc);
  ASSERT_TRUE(doc.contains(plc::state_reg::kVerdict));
  const auto verdicts = codes_in(doc.at(plc::state_reg::kVerdict).meaning);
  EXPECT_EQ(verdicts.size(), plc::kVerdicts.size());
  for (const auto& v : plc::kVerdicts) {
    ASSERT_TRUE(verdicts.contains(static_cast<int>(v.value))) << v.name;
    EXPECT_EQ(verdicts.at(static_cast<int>(v.value)), v.name);
  }
  ASSERT_TRUE(doc.contains(plc::state_reg::kState));
  const auto states = codes_in(doc.at(plc::state_reg::kState).meaning);
  EXPECT_EQ(states.size(), plc::kStateValues.size());
  for (const auto& s : plc::kStateValues) EXPECT_EQ(states.at(static_cast<int>(s.value)), s.name);
}

TEST_F(PlcRegisterMapDoc, StateValuesTableMatches) {
  const auto rows = table_under(lines_, "### State values");
  ASSERT_EQ(rows.size(), plc::kStateValues.size());
  for (const auto& s : plc::kStateValues) {
    const auto value = static_cast<std::size_t>(s.value);
    ASSERT_LT(value, rows.size());
    EXPECT_EQ(rows[value][0], std::to_string(value));
    EXPECT_EQ(rows[value][1], s.name);
  }
}

TEST_F(PlcRegisterMapDoc, ResultCodesTableMatches) {
  const auto rows = table_under(lines_, "## 6.");
  std::map<int, Row> doc;
  for (const Row& row : rows) {
    if (row.size() >= 3 && is_number(row[0])) doc[std::stoi(row[0])] = row;
  }
  EXPECT_EQ(doc.size(), plc::kResultCodes.size());
  for (const auto& c : plc::kResultCodes) {
    const int value = static_cast<int>(c.value);
    ASSERT_TRUE(doc.contains(value)) << c.name;
    EXPECT_EQ(doc.at(value)[1], c.name);
    EXPECT_EQ(doc.at(value)[2].find("our extension") != std::string::npos, c.extension) << c.name;
    EXPECT_STREQ(to_string(c.value), c.name.data());
  }
}

// The header on its own: fields in address order, inside their block, none overlapping (an f32
// takes two registers).
TEST(PlcRegisterMap, FieldsAreOrderedInsideTheirBlockAndDisjoint) {
  auto check = [](const auto& block, std::size_t size) {
    std::size_t next_free = 0;
    for (const plc::RegisterField& f : block) {
      const std::size_t width = f.type == plc::RegisterType::f32 ? 2 : 1;
      EXPECT_GE(f.address, next_free) << f.name;
      EXPECT_LE(f.address + width, size) << f.name;
      next_free = f.address + width;
    }
  };
  check(plc::kCommandBlock, kPlcCommandRegisters);
  check(plc::kStateBlock, kPlcStateRegisters);
  EXPECT_STREQ(to_string(static_cast<ResultCode>(99)), "UNKNOWN");
  EXPECT_STREQ(to_string(static_cast<PlcStateValue>(6)), "UNKNOWN");
  EXPECT_STREQ(to_string(static_cast<Verdict>(4)), "unknown");
}

}  // namespace
}  // namespace cellalign
